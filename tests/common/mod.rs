//! Helpers shared by the integration tests (each test file is its own crate and includes this with `mod common;`).

/// libtorch has one process-global random generator and the test harness runs a file's tests on parallel threads:
/// a test that seeds it or draws from it (sampling, `Model::new_init`, training) while another does would interleave
/// their draws, and its result would no longer be a function of its seed. Every such test holds this lock.
pub fn torch_rng_lock() -> std::sync::MutexGuard<'static, ()> {
    static TORCH_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());
    // A test that panicked while holding the lock poisons it; the generator is still usable, so go on.
    TORCH_RNG.lock().unwrap_or_else(|e| e.into_inner())
}
