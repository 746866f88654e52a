//! Two independent pieces of one forward pass run side by side: the calling thread does one, a scoped helper thread
//! the other, with as many intra-op threads as the caller. On two cores, one intra-op thread each beats two
//! intra-op threads on one piece at a time: the small kernels of `lite` do not split well over two threads.
use tch::Tensor;

/// A shared reference handed to the helper thread. tch marks `Tensor` `Send` but not `Sync` because of its in-place
/// methods; the forward passes run here only read the parameters (as concurrent TorchScript inference does, which
/// tch marks `Sync`), and every activation a helper touches is its own.
struct ReadOnly<'a, T>(&'a T);
// SAFETY: see above: the helper calls only non-mutating forward methods on `T` and on its own input tensors.
unsafe impl<T> Send for ReadOnly<'_, T> {}

impl<'a, T> ReadOnly<'a, T> {
    fn get(&self) -> &'a T {
        self.0
    }
}

/// Run `a(shared)` on a helper thread while `b()` runs on this one; both under `no_grad`. Returns (a's, b's).
/// `a` gets everything it reads through `shared` (model parts, inputs), so it captures nothing.
pub fn join<T, A, B, RB>(shared: &T, a: A, b: B) -> (Tensor, RB)
where
    A: FnOnce(&T) -> Tensor + Send,
    B: FnOnce() -> RB,
{
    let r = ReadOnly(shared);
    // OpenMP's thread count is per calling thread: a fresh helper starts with libtorch's default (all cores).
    let threads = tch::get_num_threads();
    std::thread::scope(|s| {
        let h = s.spawn(move || {
            let shared = r.get();
            tch::set_num_threads(threads);
            tch::no_grad(|| a(shared))
        });
        let rb = b();
        (h.join().unwrap_or_else(|p| std::panic::resume_unwind(p)), rb)
    })
}

#[cfg(test)]
mod tests {
    use crate::model::{DdimSampler, LoadOptions, WeightsSource};
    use tch::{Device, Kind, Tensor};

    /// The shipped lite weights, serial and split over two threads, on one frame: the backbone's outputs are the
    /// same bits (the two branches compute exactly what they did one after the other), and so are the candidates
    /// (each half runs the same kernels on fewer rows).
    #[test]
    fn two_threads_compute_what_one_does() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/lite.safetensors");
        let load = |parallel| LoadOptions { source: WeightsSource::File(path.clone()), device: Device::Cpu, force_bf16_on_cpu: false, parallel_on_cpu: Some(parallel) }.load().unwrap().0;
        let (serial, split) = (load(false), load(true));
        tch::manual_seed(7);
        let opts = (Kind::Float, Device::Cpu);
        let image = Tensor::rand([1, 3, 128, 512], opts) * 255.0;
        let lidar = Tensor::rand([1, 1, 256, 256], opts);
        let (tp, speed) = (Tensor::from_slice(&[12.0f32, -3.0]).view([1, 2]), Tensor::from_slice(&[4.0f32]).view([1, 1]));
        let noise = Tensor::randn([128, 8, 2], opts);
        let run = |m: &crate::model::Model| {
            tch::no_grad(|| {
                let enc = m.net.encode(&image, &lidar, &tp, &speed, &crate::model::command_one_hot(&[4], Device::Cpu));
                let sampler = DdimSampler::new(&m.net.schedule, 2, 0.0, m.net.config().diffusion.clip_sample).unwrap();
                (enc.backbone.lidar_features.shallow_clone(), enc.backbone.image_grid.shallow_clone(), m.net.sample(&enc.memory, 128, &sampler, Some(&noise)))
            })
        };
        let (a, b) = (run(&serial), run(&split));
        assert!(a.0.equal(&b.0) && a.1.equal(&b.1), "backbone outputs differ");
        let max_diff = (&a.2 - &b.2).abs().max().double_value(&[]);
        assert!(a.2.equal(&b.2), "candidates differ by up to {max_diff:.3e} m");
        assert!(a.2.abs().max().double_value(&[]) > 1.0, "a real trajectory, not zeros");
    }
}
