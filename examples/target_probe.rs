//! The target probe: does a model turn where its target point says, or where the road in its sensors goes?
//!
//!     cargo run --release --example target_probe -- [--whole] <dataset dir> <weights.safetensors>...
//!
//! Uses the turning frames of the validation routes `endfuser train` holds out of that dataset (every 10th route;
//! with `--whole` all its routes, for a collection with a seed of its own that no model trained on):
//! those whose label ends (8th waypoint, 2 s ahead) at least 1.5 m to a side, up to 384. Each is planned three times
//! (`train::target_response`, the mean of 32 DDIM candidates, 2 steps, the same noise each time) with the target
//! point as recorded, mirrored across the heading (y → −y) and straight ahead at the same distance. Printed per
//! weights and per band of the recorded target's lateral offset: the gain of the plan's lateral end on the label's
//! (least squares through the origin; 1 = turns as the expert did), how often the plan ends on the label's side,
//! and the same gain with the rewritten targets. A planner that follows its instruction has a negative gain with
//! the mirrored target wherever the target is to a side; one that reads the turn off the road keeps its gain.
use anyhow::{bail, Result};
use endfuser::model::Model;
use endfuser::train::{gain_through_origin, target_response, HeldOut, TargetResponse, TARGET_VARIANTS};
use std::path::Path;
use tch::Device;

const TURN_M: f64 = 1.5;
const MAX_FRAMES: usize = 384;

fn main() -> Result<()> {
    let mut args: Vec<String> = std::env::args().skip(1).collect();
    let whole = args.first().is_some_and(|a| a == "--whole");
    if whole {
        args.remove(0);
    }
    let (data_dir, weights) = match args.as_slice() {
        [data_dir, weights @ ..] if !weights.is_empty() => (data_dir, weights),
        _ => bail!("usage: target_probe [--whole] <dataset dir> <weights.safetensors>..."),
    };
    let models: Vec<Model> = weights.iter().map(|w| Model::load(Path::new(w), Device::Cpu)).collect::<Result<_, _>>()?;
    let image_size = models[0].net.config().backbone.image_size;
    let held_out = if whole { HeldOut::load_whole(Path::new(data_dir), image_size, false)? } else { HeldOut::load(Path::new(data_dir), image_size, false)? };
    let HeldOut { routes, cache: val, max_hits } = held_out;
    let label_y: Vec<f32> = Vec::try_from(val.waypoints.narrow(0, 0, val.frames).select(1, 7).select(1, 1).contiguous())?;
    let turning: Vec<i64> = (0..val.frames).filter(|&i| label_y[i as usize].abs() as f64 >= TURN_M).take(MAX_FRAMES).collect();
    println!("{} turning frames (label ≥ {TURN_M} m to a side at 2 s) of {} validation frames from {} routes\n", turning.len(), val.frames, routes.len());
    let variants = &TARGET_VARIANTS[1..];
    println!("| weights | target's lateral offset | frames | gain | plan on the label's side | {} |", variants.iter().map(|v| format!("gain, target {v}")).collect::<Vec<_>>().join(" | "));
    println!("|---|---|---:|---:|---:|{}", "---:|".repeat(variants.len()));
    let bands: [(&str, f64, f64); 3] = [("all", 0.0, f64::INFINITY), ("≤ 2 m (ahead)", 0.0, 2.0), ("> 2 m (to a side)", 2.0, f64::INFINITY)];
    for (w, model) in weights.iter().zip(&models) {
        let rows = target_response(model, &val, &turning, 32, 2, max_hits)?;
        for (band, lo, hi) in bands {
            let inside: Vec<&TargetResponse> = rows.iter().filter(|r| r.target[1].abs() >= lo && r.target[1].abs() < hi).collect();
            let gain = |v: usize| gain_through_origin(&inside.iter().map(|r| (r.label_y, r.plan_y[v])).collect::<Vec<_>>());
            let same_side = inside.iter().filter(|r| r.plan_y[0].signum() == r.label_y.signum()).count();
            let share = 100.0 * same_side as f64 / inside.len().max(1) as f64;
            let rewritten: Vec<String> = (1..TARGET_VARIANTS.len()).map(|v| format!("{:.2}", gain(v))).collect();
            println!("| {w} | {band} | {} | {:.2} | {share:.0} % | {} |", inside.len(), gain(0), rewritten.join(" | "));
        }
    }
    Ok(())
}
