//! `endfuser samples`: the training samples of TF++-layout route folders after the node's own image and LiDAR
//! preprocessing ([`endfuser::samples`]), for checking another loader (endfuser_torch.data) against.
use anyhow::{Context, Result};
use clap::Args;
use endfuser::dataset::reader::find_routes;
use endfuser::model::Config;
use endfuser::samples::{Preprocessor, SampleSet};
use std::path::PathBuf;
use tch::{Kind, Tensor};

#[derive(Args)]
pub struct SamplesArgs {
    /// Dataset roots or route folders; every route under them is read, whatever its score.
    #[arg(required = true, num_args = 1..)]
    routes: Vec<PathBuf>,
    /// The model preset whose image size the images are resized to.
    #[arg(long, default_value = "lite")]
    preset: String,
    /// Append each frame's camera-shift twin (`rgb_augmented/`) after the plain frames.
    #[arg(long)]
    shifted: bool,
    /// safetensors: `image` (N,3,H,W u8 RGB), `lidar` (N,1,256,256 f32, the model input), `target_point` (N,2),
    /// `speed` (N,1), `command` (N,6; the one-hot driving command), `waypoints` (N,8,2) (CARLA ego frame, m, m/s),
    /// `bev_semantics` (N,256,256 u8) when labelled.
    #[arg(long)]
    out: PathBuf,
}

pub fn run(a: SamplesArgs) -> Result<()> {
    let cfg = Config::preset(&a.preset).with_context(|| format!("unknown preset `{}` (have {:?})", a.preset, Config::PRESETS))?;
    let routes = find_routes(&a.routes, true)?;
    let hw = cfg.backbone.image_size;
    let c = SampleSet::build_with(&routes, hw, 1, "sample", a.shifted)?;
    let max_hits = Preprocessor::new(hw).max_hits() as f64;
    let mut out = vec![
        ("image".to_string(), c.images),
        ("lidar".into(), c.bevs.to_kind(Kind::Float) / max_hits),
        ("target_point".into(), c.target_points),
        ("speed".into(), c.speeds),
        ("command".into(), c.commands),
        ("waypoints".into(), c.waypoints),
    ];
    if let Some(b) = c.bev_labels {
        out.push(("bev_semantics".into(), b));
    }
    let out: Vec<(String, Tensor)> = out.into_iter().map(|(k, t)| (k, t.contiguous())).collect();
    Tensor::write_safetensors(&out, &a.out).with_context(|| format!("writing {}", a.out.display()))?;
    eprintln!("wrote {} samples from {} routes to {}", out[0].1.size()[0], routes.len(), a.out.display());
    Ok(())
}
