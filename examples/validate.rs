//! Score weights on the validation routes `endfuser train` holds out of a dataset, exactly as the trainer does after
//! every epoch (same frames, candidates, DDIM steps and seed), and print the numbers as JSON, one line per weights
//! file: minADE / minFDE, selected ADE, the σ²_s distribution, and the controller's stop agreement.
//!
//!     cargo run --release --example validate -- [--frames N] <dataset dir> <weights.safetensors>...
//!
//! `--frames` scores the first N validation frames instead of the trainer's 256 (which come from the first one or
//! two validation routes only).
use anyhow::{bail, Result};
use endfuser::model::Model;
use endfuser::train::{data, split_routes, validate, TrainConfig};
use std::path::{Path, PathBuf};
use tch::Device;

fn main() -> Result<()> {
    let mut args: Vec<String> = std::env::args().skip(1).collect();
    let mut cfg = TrainConfig::default();
    if args.first().map(String::as_str) == Some("--frames") && args.len() > 1 {
        cfg.val_frames = args[1].parse()?;
        args.drain(..2);
    }
    let (data_dir, weights) = match args.as_slice() {
        [data_dir, weights @ ..] if !weights.is_empty() => (data_dir, weights),
        _ => bail!("usage: validate [--frames N] <dataset dir> <weights.safetensors>..."),
    };
    cfg.data = vec![PathBuf::from(data_dir)];
    let (_, val_routes) = split_routes(&cfg)?;
    let mut cache = None;
    for w in weights {
        let model = Model::load(Path::new(w), Device::Cpu)?;
        let hw = model.net.config().backbone.image_size;
        let val = cache.get_or_insert_with(|| data::Cache::build(&val_routes, hw, 2, "validation"));
        let val = val.as_ref().map_err(|e| anyhow::anyhow!("{e:#}"))?;
        let max_hits = data::Preprocessor::new(hw).max_hits() as f64;
        let v = validate(&model, val, &cfg, max_hits)?;
        println!("{}", serde_json::json!({ "weights": w, "val": v }));
    }
    Ok(())
}
