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
//!
//! Then the bearing sweep: on up to 96 straight-road frames (the label within 0.5 m of straight at 2 s, the car
//! moving), the target put 25 m away at bearings from 0° to 150° left and right, and the plan's mean bearing at 2 s.
//! A car that turns too little mid-junction sees its target swing towards and past 90°, where the expert's own
//! frames (whose shares by bearing are printed) seldom put it.
use anyhow::{bail, Result};
use endfuser::model::Model;
use endfuser::train::sampling::target_bearings_deg;
use endfuser::train::HeldOut;
use probes::{gain_through_origin, target_response, TargetResponse, TargetRewrite};

#[path = "common/probes.rs"]
mod probes;
use std::path::Path;
use tch::Device;

const TURN_M: f64 = 1.5;
const MAX_FRAMES: usize = 384;
const SWEEP_FRAMES: usize = 96;
const SWEEP_DISTANCE_M: f64 = 25.0;
const SWEEP_DEG: [f64; 8] = [0.0, 30.0, 45.0, 60.0, 75.0, 90.0, 120.0, 150.0];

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
    let rewrites = [TargetRewrite::Recorded, TargetRewrite::Mirrored, TargetRewrite::StraightAhead];
    println!("| weights | target's lateral offset | frames | gain | plan on the label's side | gain, target mirrored | gain, target straight ahead |");
    println!("|---|---|---:|---:|---:|---:|---:|");
    let bands: [(&str, f64, f64); 3] = [("all", 0.0, f64::INFINITY), ("≤ 2 m (ahead)", 0.0, 2.0), ("> 2 m (to a side)", 2.0, f64::INFINITY)];
    for (w, model) in weights.iter().zip(&models) {
        let rows = target_response(model, &val, &turning, &rewrites, 32, 2, max_hits)?;
        for (band, lo, hi) in bands {
            let inside: Vec<&TargetResponse> = rows.iter().filter(|r| r.target[1].abs() >= lo && r.target[1].abs() < hi).collect();
            let gain = |v: usize| gain_through_origin(&inside.iter().map(|r| (r.label_end[1], r.plan_ends[v][1])).collect::<Vec<_>>());
            let same_side = inside.iter().filter(|r| r.plan_ends[0][1].signum() == r.label_end[1].signum()).count();
            let share = 100.0 * same_side as f64 / inside.len().max(1) as f64;
            println!("| {w} | {band} | {} | {:.2} | {share:.0} % | {:.2} | {:.2} |", inside.len(), gain(0), gain(1), gain(2));
        }
    }

    // The bearing sweep: on straight-road frames where the car is moving, the target put 25 m away at each bearing.
    // Mid-turn, a car that turns too little sees its target swing past 90°; what does the plan do there?
    let label_x: Vec<f32> = Vec::try_from(val.waypoints.narrow(0, 0, val.frames).select(1, 7).select(1, 0).contiguous())?;
    let straight: Vec<i64> = (0..val.frames).filter(|&i| label_y[i as usize].abs() < 0.5 && label_x[i as usize] > 4.0).take(SWEEP_FRAMES).collect();
    let bearings: Vec<f64> = target_bearings_deg(&val.target_points.narrow(0, 0, val.frames))?.iter().map(|b| b.abs()).collect();
    let share = |lo: f64, hi: f64| 100.0 * bearings.iter().filter(|b| **b >= lo && **b < hi).count() as f64 / bearings.len() as f64;
    println!("\nThe expert's own frames (all {} validation frames) have the target at a bearing of 0–30° on {:.1} %, 30–60° on {:.1} %, 60–90° on {:.1} %, 90° or more on {:.2} %.", bearings.len(), share(0.0, 30.0), share(30.0, 60.0), share(60.0, 90.0), share(90.0, 181.0));
    println!("\nBearing sweep: {} straight-road frames (label within 0.5 m of straight at 2 s, moving), the target {SWEEP_DISTANCE_M} m away at each bearing (positive = left, REP-103); the plan's bearing at 2 s, mean over frames, left / right:\n", straight.len());
    println!("| weights | {} |", SWEEP_DEG.iter().map(|b| format!("{b}°")).collect::<Vec<_>>().join(" | "));
    println!("|---|{}", "---:|".repeat(SWEEP_DEG.len()));
    // CARLA bearings are positive to the right: a left target at b° REP-103 is −b° CARLA.
    let sweep: Vec<TargetRewrite> = SWEEP_DEG.iter().flat_map(|&b| [-b, b]).map(|b| TargetRewrite::At { distance_m: SWEEP_DISTANCE_M, bearing_deg: b }).collect();
    for (w, model) in weights.iter().zip(&models) {
        let rows = target_response(model, &val, &straight, &sweep, 32, 2, max_hits)?;
        let mean_bearing = |v: usize| rows.iter().map(|r| r.plan_ends[v][1].atan2(r.plan_ends[v][0]).to_degrees()).sum::<f64>() / rows.len().max(1) as f64;
        let cells: Vec<String> = (0..SWEEP_DEG.len()).map(|k| format!("{:+.0} / {:+.0}", -mean_bearing(2 * k), -mean_bearing(2 * k + 1))).collect();
        println!("| {w} | {} |", cells.join(" | "));
    }
    Ok(())
}
