//! The recovery probe: does a model steer back onto its path when the car is off it?
//!
//!     cargo run --release --example recovery_probe -- <dataset dir> <weights.safetensors>...
//!
//! Uses the validation routes `endfuser train` holds out of that dataset (every 10th route) with their camera-shift
//! twins (the car moved U[−1, 1] m sideways and turned U[−5, 5]° by default, the labels moved with it), up to 512 frames, the
//! mean of 32 DDIM candidates (2 steps) per frame. Printed per waypoint (0.25 s apart): the gain of the plan's lateral
//! change on the label's (`train::recovery_pairs`). Lane keeping closed loop needs gains near 1 at the waypoints
//! the PID aims at (a few metres ahead); a gain well under 1 lets every offset grow into a drift. Each gain is given
//! over all pairs and within two bands of the label's offset (≤ 1 m, > 1 m), with the number of pairs.
use anyhow::{bail, Result};
use endfuser::model::Model;
use endfuser::train::HeldOut;
use probes::{gain_through_origin, recovery_pairs};

#[path = "common/probes.rs"]
mod probes;
use std::path::Path;
use tch::Device;

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (data_dir, weights) = match args.as_slice() {
        [data_dir, weights @ ..] if !weights.is_empty() => (data_dir, weights),
        _ => bail!("usage: recovery_probe <dataset dir> <weights.safetensors>..."),
    };
    let models: Vec<Model> = weights.iter().map(|w| Model::load(Path::new(w), Device::Cpu)).collect::<Result<_, _>>()?;
    let HeldOut { routes: val_routes, cache: val, max_hits } = HeldOut::load(Path::new(data_dir), models[0].net.config().backbone.image_size, true)?;
    let frames = 512.min(val.frames);
    println!("{frames} validation frames (and their camera-shift twins) from {} routes\n", val_routes.len());
    println!("| weights | {} |", (0..8).map(|w| format!("gain wp{w} ({:.2} s)", 0.25 * (w + 1) as f64)).collect::<Vec<_>>().join(" | "));
    println!("|---|{}", "---:|".repeat(8));
    // Also within bands of the label's offset at each waypoint: a collection with `--shift-max-m 2` shows whether
    // a model trained on TF++'s ±1 m still steers back from offsets it never saw.
    let bands: [(&str, f64, f64); 3] = [("all", 0.0, f64::INFINITY), ("|offset| ≤ 1 m", 0.0, 1.0), ("|offset| > 1 m", 1.0, f64::INFINITY)];
    for (w, model) in weights.iter().zip(&models) {
        let pairs = recovery_pairs(model, &val, frames, 32, 2, max_hits)?;
        for (band, lo, hi) in bands {
            let gains: Vec<String> = pairs
                .iter()
                .map(|p| {
                    let inside: Vec<(f64, f64)> = p.iter().copied().filter(|(x, _)| x.abs() > lo && x.abs() <= hi).collect();
                    format!("{:.2} ({})", gain_through_origin(&inside), inside.len())
                })
                .collect();
            println!("| {w}, {band} | {} |", gains.join(" | "));
        }
    }
    Ok(())
}
