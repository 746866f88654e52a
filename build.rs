//! Link-time fixes for libtorch that tch does not do itself.
//!
//! 1. `libtorch_cuda.so` is linked with `--no-as-needed`. The Rust code never references a symbol in it directly,
//!    so with the default `--as-needed` the linker drops it and `tch::Cuda::is_available()` is silently false.
//! 2. An rpath to the libtorch lib dir, so the binary (and the test binaries) run without `LD_LIBRARY_PATH`.
use std::path::PathBuf;

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    // Exported by torch-sys through its `links = "tch"` key.
    let Ok(lib_dir) = std::env::var("DEP_TCH_LIBTORCH_LIB") else {
        println!("cargo:warning=DEP_TCH_LIBTORCH_LIB not set; no rpath and no CUDA linking");
        return;
    };
    let lib_dir = PathBuf::from(lib_dir);
    println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib_dir.display());
    if lib_dir.join("libtorch_cuda.so").exists() {
        println!("cargo:rustc-link-search=native={}", lib_dir.display());
        println!("cargo:rustc-link-arg=-Wl,--no-as-needed");
        println!("cargo:rustc-link-arg=-ltorch_cuda");
        println!("cargo:rustc-link-arg=-Wl,--as-needed");
    }
}
