//! The copycat probe: how much a model's planned speed follows its ego-speed input on held-out frames.
//!
//!     cargo run --release --example speed_probe -- <dataset dir> <weights.safetensors>...
//!
//! Uses the validation routes `endfuser train` holds out of that dataset (every 10th route), 256 frames, 32 DDIM
//! candidates per frame with 2 steps, the speed input set to 0, 2, 4, 8, 10 and 12 m/s on every frame. Printed: the mean
//! planned (Algorithm 1) speed per input. The expert speeds up from a standstill where the road is free and never
//! holds more than 8 m/s; a planner that copies its speed input plans ~0 at 0 and ≥ 12 at 12.
use anyhow::{bail, Result};
use endfuser::model::Model;
use endfuser::train::sampling::label_speeds;
use endfuser::train::HeldOut;
use probes::speed_response;

#[path = "common/probes.rs"]
mod probes;
use std::path::Path;
use tch::Device;

const SPEEDS: [f64; 6] = [0.0, 2.0, 4.0, 8.0, 10.0, 12.0];

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (data_dir, weights) = match args.as_slice() {
        [data_dir, weights @ ..] if !weights.is_empty() => (data_dir, weights),
        _ => bail!("usage: speed_probe <dataset dir> <weights.safetensors>..."),
    };
    let models: Vec<Model> = weights.iter().map(|w| Model::load(Path::new(w), Device::Cpu)).collect::<Result<_, _>>()?;
    let HeldOut { routes: val_routes, cache: val, max_hits } = HeldOut::load(Path::new(data_dir), models[0].net.config().backbone.image_size, false)?;
    let frames = 256.min(val.len());
    let label_speed = label_speeds(&val.waypoints.narrow(0, 0, frames))?.iter().sum::<f64>() / frames as f64;
    println!("{frames} validation frames from {} routes; mean label speed (Algorithm 1) {label_speed:.2} m/s\n", val_routes.len());
    println!("| weights | {} |", SPEEDS.map(|v| format!("input {v} m/s")).join(" | "));
    println!("|---|{}", "---:|".repeat(SPEEDS.len()));
    for (w, model) in weights.iter().zip(&models) {
        let rows = speed_response(model, &val, frames, 32, 2, &SPEEDS, max_hits)?;
        println!("| {w} | {} |", rows.iter().map(|(_, p)| format!("{p:.2}")).collect::<Vec<_>>().join(" | "));
    }
    Ok(())
}
