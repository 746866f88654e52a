//! `endfuser features`: the parity tool. Dumps every backbone stage, the LiDAR features, the image grid, the memory
//! tokens and one DDIM run to safetensors, for the PyTorch comparison in `tests/python/test_parity.py`; given labels,
//! steps and noises, also the x0 loss (Eq. 3) on them, for the PyTorch trainer's.
use super::common::{ModelArgs, SamplingArgs};
use anyhow::{Context, Result};
use clap::Args;
use endfuser::model::DdimSampler;
use endfuser::planning::RoadOption;
use std::path::PathBuf;
use tch::{Device, Tensor};

#[derive(Args)]
pub struct FeaturesArgs {
    #[command(flatten)]
    model: ModelArgs,
    /// A TF++ backbone checkpoint (TF++ keys) to load into `backbone.*` after building the model.
    #[arg(long)]
    backbone: Option<PathBuf>,
    /// safetensors with `image` (1,3,H,W; RGB 0..255), `lidar` (1,1,256,256), `target_point` (1,2; CARLA ego, m),
    /// `speed` (1,1; m/s), `command` (1,6; the one-hot of TF++'s driving command, needed by a model with
    /// `use_discrete_command`, else LANEFOLLOW) and optionally `noise` (N,8,2) for the DDIM run. A batch of B frames
    /// is allowed without `noise`. With `waypoints` (B,8,2; CARLA ego, m), `k` (B; int64 diffusion steps) and `eps`
    /// (B·m,8,2; row i·m + j is frame i's j-th noise) also the x0 loss (Eq. 3) on them, as `x0_loss`.
    #[arg(long)]
    inputs: PathBuf,
    #[arg(long)]
    output: PathBuf,
    #[command(flatten)]
    sampling: SamplingArgs,
}

pub fn run(a: FeaturesArgs) -> Result<()> {
    let (mut model, _) = a.model.load()?;
    if let Some(b) = &a.backbone {
        model.load_backbone(b)?;
    }
    let inputs: std::collections::HashMap<String, Tensor> = Tensor::read_safetensors(&a.inputs).with_context(|| format!("reading {}", a.inputs.display()))?.into_iter().collect();
    let get = |k: &str| inputs.get(k).map(|t| t.to_device(model.device)).with_context(|| format!("{}: no tensor `{k}`", a.inputs.display()));
    let (image, lidar, tp, speed) = (get("image")?, get("lidar")?, get("target_point")?, get("speed")?);
    let command = if inputs.contains_key("command") || model.net.uses_command() {
        get("command").context("the model reads the driving command (denoiser.use_discrete_command)")?
    } else {
        endfuser::model::command_one_hot(&vec![RoadOption::LaneFollow.code(); image.size()[0] as usize], model.device)
    };
    let s = a.sampling.overrides().resolve(&model);
    let d = &model.net.config().diffusion;
    let sampler = DdimSampler::new(&model.net.schedule, s.ddim_steps, s.eta, d.clip_sample)?;
    let mut out: Vec<(String, Tensor)> = vec![];
    tch::no_grad(|| -> Result<()> {
        let enc = model.net.encode(&image, &lidar, &tp, &speed, &command);
        for (i, (im, li)) in enc.backbone.stage_image.iter().zip(&enc.backbone.stage_lidar).enumerate() {
            out.push((format!("stage{i}.image"), im.shallow_clone()));
            out.push((format!("stage{i}.lidar"), li.shallow_clone()));
        }
        out.push(("lidar_features".into(), enc.backbone.lidar_features.shallow_clone()));
        out.push(("image_grid".into(), enc.backbone.image_grid.shallow_clone()));
        if let Some(bev) = model.net.backbone.bev_features(&enc.backbone.lidar_features) {
            out.push(("bev_features".into(), bev));
        }
        if let Some(logits) = model.net.bev_semantic_logits(&enc.backbone.lidar_features) {
            out.push(("bev_semantic".into(), logits));
        }
        out.push(("memory".into(), enc.memory.tokens.shallow_clone()));
        if let (Some(wps), Some(k), Some(eps)) = (inputs.get("waypoints"), inputs.get("k"), inputs.get("eps")) {
            let dev = model.device;
            let l = model.net.diffusion_loss(&enc.memory, &wps.to_device(dev), &k.to_device(dev), &eps.to_device(dev));
            out.push(("x0_loss".into(), l.view([1])));
        }
        if image.size()[0] == 1 {
            tch::manual_seed(s.seed.unwrap_or(0));
            let noise = inputs.get("noise");
            let n = noise.map(|z| z.size()[0]).unwrap_or(s.num_candidates);
            out.push(("candidates".into(), model.net.sample(&enc.memory, n, &sampler, noise)));
        }
        Ok(())
    })?;
    let out: Vec<(String, Tensor)> = out.into_iter().map(|(k, t)| (k, t.to_device(Device::Cpu).to_kind(tch::Kind::Float).contiguous())).collect();
    Tensor::write_safetensors(&out, &a.output).with_context(|| format!("writing {}", a.output.display()))?;
    eprintln!("wrote {} tensors to {}", out.len(), a.output.display());
    Ok(())
}
