//! EnDfuser: a diffusion-ensemble planner on a TransFuser++ backbone, with the uncertainty (speed variance) and
//! control logic of the paper, on libtorch through tch.
//!
//! Data flow: [`preprocess`] (sensor buffers → model inputs, the one REP-103 → CARLA conversion) → [`model`]
//! (backbone once per frame, DDIM over N candidates) → [`planning`] (Algorithm 1, safety rule, PID).
//! [`pipeline`] runs the three in order with per-stage timings.
pub mod frames;
pub mod bag;
pub mod model;
pub mod pipeline;
pub mod planning;
pub mod preprocess;
pub mod ros;
pub mod scene;
pub mod sim;
pub mod train;

/// `cpu`, `cuda` or `cuda:N`.
pub fn cli_device(s: &str) -> anyhow::Result<tch::Device> {
    let d = match s {
        "cpu" => tch::Device::Cpu,
        "cuda" => tch::Device::Cuda(0),
        s if s.starts_with("cuda:") => tch::Device::Cuda(s[5..].parse().map_err(|_| anyhow::anyhow!("device `{s}`: expected cuda:N"))?),
        s => anyhow::bail!("unknown device `{s}` (cpu, cuda, cuda:N)"),
    };
    if d.is_cuda() && !tch::Cuda::is_available() {
        anyhow::bail!("device `{s}` requested but CUDA is not available to libtorch");
    }
    Ok(d)
}
