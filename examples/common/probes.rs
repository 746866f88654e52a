//! Diagnostic probes of a trained model on validation frames, shared by the `speed_probe`, `recovery_probe` and
//! `target_probe` examples: how the plan's speed follows the speed input, how its lateral offset follows a camera
//! shift, and how it follows a moved target point.
#![allow(dead_code)]
use anyhow::{bail, Result};
use endfuser::model::{DdimSampler, Model};
use endfuser::planning::{candidate_speed, mean_trajectory, trajectories, Trajectory};
use endfuser::train::cache::Cache;
use endfuser::train::loss::{batch, Batch};
use endfuser::train::validate::{lidar_features, sample_flat, sample_flat_from};
use tch::{Device, Tensor};

/// The copycat probe: the mean Algorithm-1 speed of `candidates` DDIM candidates over the first `frames` validation
/// frames with the ego-speed input set to each of `speeds` (m/s), whatever the frame's real speed. The expert
/// (IDM towards ≤ 8 m/s, ≤ 2 m/s² up) plans to speed up from a standstill on a free road and to slow down above
/// 8 m/s; a planner that copies its speed input plans the input back. Returns (input, mean planned speed) pairs.
pub fn speed_response(model: &Model, val: &Cache, frames: i64, candidates: i64, steps: i64, speeds: &[f64], max_hits: f64) -> Result<Vec<(f64, f64)>> {
    let n = val.len().min(frames);
    let sampler = DdimSampler::new(&model.net.schedule, steps, 0.0, model.net.config().diffusion.clip_sample)?;
    // The backbone does not see the speed: its features (and the target points) once per batch, for every speed.
    let batches: Vec<(Tensor, Tensor, Tensor, Tensor)> = (0..n)
        .step_by(8)
        .map(|start| {
            let idx: Vec<i64> = (start..(start + 8).min(n)).collect();
            let b = batch(val, &idx, model.device, max_hits, None);
            (lidar_features(model, &b), b.tp.shallow_clone(), b.speed.shallow_clone(), b.command.shallow_clone())
        })
        .collect();
    let mut out = vec![];
    for &v in speeds {
        tch::manual_seed(11);
        let mut planned = 0.0;
        for (features, tp, speed, command) in &batches {
            let c = sample_flat_from(model, features, tp, &speed.full_like(v), command, candidates, &sampler)?;
            planned += trajectories(&c).map(|t| candidate_speed(&t)).sum::<f64>() / candidates as f64;
        }
        out.push((v, planned / n as f64));
    }
    Ok(out)
}

/// The recovery probe: how far the model's plan moves when the car is moved off its path. Each validation frame
/// and its camera-shift twin (the same moment seen from a car shifted sideways and turned, by default up to 1 m and
/// 5°, with the labels moved into that frame) give, at every waypoint, the label's lateral change `d_label` (CARLA
/// y, twin minus plain) and the plan's `d_pred` (the mean of `candidates` DDIM candidates, twin minus plain).
/// Returned per waypoint: the (d_label, d_pred) pairs. Their least-squares gain through the origin
/// ([`gain_through_origin`]) is 1 when the plan steers back onto the path as the expert's label does, and 0 when the
/// plan ignores where the car is (it drifts with any offset).
pub fn recovery_pairs(model: &Model, val: &Cache, frames: i64, candidates: i64, steps: i64, max_hits: f64) -> Result<[Vec<(f64, f64)>; 8]> {
    if !val.has_shifted {
        bail!("the recovery probe needs the camera-shift twins (a cache built with shifted = true)");
    }
    let n = val.frames.min(frames);
    let sampler = DdimSampler::new(&model.net.schedule, steps, 0.0, model.net.config().diffusion.clip_sample)?;
    let mut pairs: [Vec<(f64, f64)>; 8] = Default::default();
    tch::manual_seed(13);
    let lateral = |t: &Trajectory| -> [f64; 8] { std::array::from_fn(|w| t[w][1] as f64) };
    for start in (0..n).step_by(4) {
        let plain: Vec<i64> = (start..(start + 4).min(n)).collect();
        let idx: Vec<i64> = plain.iter().copied().chain(plain.iter().map(|i| i + val.frames)).collect();
        let b = batch(val, &idx, model.device, max_hits, None);
        let labels: Vec<[f64; 8]> = label_trajectories(&b)?.iter().map(lateral).collect();
        let plans: Vec<[f64; 8]> = mean_plans(model, &b, candidates, &sampler)?.iter().map(lateral).collect();
        let k = plain.len();
        for f in 0..k {
            for w in 0..8 {
                pairs[w].push((labels[f + k][w] - labels[f][w], plans[f + k][w] - plans[f][w]));
            }
        }
    }
    Ok(pairs)
}

/// Each frame's mean of `candidates` DDIM candidates (CARLA ego, m).
fn mean_plans(model: &Model, b: &Batch, candidates: i64, sampler: &DdimSampler) -> Result<Vec<Trajectory>> {
    Ok(frame_means(&sample_flat(model, b, candidates, sampler)?, candidates))
}

/// Each frame's mean candidate from flat samples (frame-major, `candidates` × 16 values per frame).
fn frame_means(flat: &[f32], candidates: i64) -> Vec<Trajectory> {
    flat.chunks_exact((candidates * 16) as usize).map(|f| mean_trajectory(&trajectories(f).collect::<Vec<_>>())).collect()
}

/// A batch's waypoint labels (CARLA ego, m).
fn label_trajectories(b: &Batch) -> Result<Vec<Trajectory>> {
    let flat: Vec<f32> = Vec::try_from(b.wps.to_device(Device::Cpu).flatten(0, -1))?;
    Ok(trajectories(&flat).collect())
}

/// How the target probe rewrites a frame's target point (CARLA ego frame, x forward, y right).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TargetRewrite {
    Recorded,
    /// Mirrored across the ego's heading (y → −y): a turn the other way.
    Mirrored,
    /// Straight ahead at the same distance: no lateral instruction at all.
    StraightAhead,
    /// At this distance and bearing (degrees, CARLA sign: positive right), whatever was recorded.
    At { distance_m: f64, bearing_deg: f64 },
}

impl TargetRewrite {
    fn apply(self, recorded: &Tensor) -> Tensor {
        match self {
            Self::Recorded => recorded.shallow_clone(),
            Self::Mirrored => recorded * Tensor::from_slice(&[1.0f32, -1.0]).to_device(recorded.device()),
            Self::StraightAhead => Tensor::cat(&[recorded.norm_scalaropt_dim(2, [1], true), recorded.narrow(1, 1, 1).zeros_like()], 1),
            Self::At { distance_m, bearing_deg } => {
                let b = bearing_deg.to_radians();
                let xy = Tensor::from_slice(&[(distance_m * b.cos()) as f32, (distance_m * b.sin()) as f32]).to_device(recorded.device());
                xy.unsqueeze(0).expand_as(recorded).contiguous()
            }
        }
    }
}

/// One frame of the target probe: the label's last waypoint, the recorded target point and the plans' last
/// waypoints (2 s ahead), one per rewrite, all CARLA ego frame (x forward, y right), m.
#[derive(Debug, Clone)]
pub struct TargetResponse {
    pub label_end: [f64; 2],
    pub target: [f64; 2],
    pub plan_ends: Vec<[f64; 2]>,
}

/// The target probe: does the plan turn where the target point says, or where the road in the sensors goes? For
/// each of `frames` (validation rows), the mean of `candidates` DDIM candidates with the target point rewritten
/// each of the ways in `rewrites`. The backbone runs once per batch, and the same starting noise serves every
/// rewrite, so the plans differ only by the target point. A planner that follows its instruction turns the other way with the mirrored target;
/// one that reads the turn off the road keeps it.
pub fn target_response(model: &Model, val: &Cache, frames: &[i64], rewrites: &[TargetRewrite], candidates: i64, steps: i64, max_hits: f64) -> Result<Vec<TargetResponse>> {
    let sampler = DdimSampler::new(&model.net.schedule, steps, 0.0, model.net.config().diffusion.clip_sample)?;
    let end = |t: &Trajectory| [t[7][0] as f64, t[7][1] as f64];
    let mut out = vec![];
    for (i, idx) in frames.chunks(8).enumerate() {
        let b = batch(val, idx, model.device, max_hits, None);
        let features = lidar_features(model, &b);
        let mut plans: Vec<Vec<Trajectory>> = vec![];
        for r in rewrites {
            tch::manual_seed(17 + i as i64);
            plans.push(frame_means(&sample_flat_from(model, &features, &r.apply(&b.tp), &b.speed, &b.command, candidates, &sampler)?, candidates));
        }
        let targets: Vec<f32> = Vec::try_from(b.tp.to_device(Device::Cpu).flatten(0, -1))?;
        for (f, label) in label_trajectories(&b)?.iter().enumerate() {
            out.push(TargetResponse {
                label_end: end(label),
                target: [targets[2 * f] as f64, targets[2 * f + 1] as f64],
                plan_ends: plans.iter().map(|p| end(&p[f])).collect(),
            });
        }
    }
    Ok(out)
}

/// Least-squares slope b of y = b·x (no intercept) over (x, y) pairs; NaN without any x ≠ 0.
pub fn gain_through_origin(pairs: &[(f64, f64)]) -> f64 {
    let (xy, xx) = pairs.iter().fold((0.0, 0.0), |(a, b), (x, y)| (a + x * y, b + x * x));
    if xx > 0.0 { xy / xx } else { f64::NAN }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn target_rewrites_by_hand() {
        let recorded = Tensor::from_slice(&[10.0f32, 4.0, 3.0, -4.0]).view([2, 2]);
        let rows = |r: TargetRewrite| -> Vec<f32> { Vec::try_from(r.apply(&recorded).view([-1])).unwrap() };
        let close = |a: Vec<f32>, b: [f32; 4]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5);
        assert_eq!(rows(TargetRewrite::Recorded), [10.0, 4.0, 3.0, -4.0]);
        assert_eq!(rows(TargetRewrite::Mirrored), [10.0, -4.0, 3.0, 4.0]);
        assert!(close(rows(TargetRewrite::StraightAhead), [116f32.sqrt(), 0.0, 5.0, 0.0]));
        // 90° CARLA = straight to the right (y right), for every frame of the batch.
        assert!(close(rows(TargetRewrite::At { distance_m: 25.0, bearing_deg: 90.0 }), [0.0, 25.0, 0.0, 25.0]));
        assert!(close(rows(TargetRewrite::At { distance_m: 2.0, bearing_deg: -60.0 }), [1.0, -3f32.sqrt(), 1.0, -3f32.sqrt()]));
    }

    #[test]
    fn recovery_gain_by_hand() {
        // y = 0.5·x exactly, then (1, 1) and (2, 0): (1·1 + 2·0) / (1 + 4) = 0.2. No x → NaN, not a fake 0.
        assert!((gain_through_origin(&[(2.0, 1.0), (-4.0, -2.0)]) - 0.5).abs() < 1e-12);
        assert!((gain_through_origin(&[(1.0, 1.0), (2.0, 0.0)]) - 0.2).abs() < 1e-12);
        assert!(gain_through_origin(&[(0.0, 3.0)]).is_nan());
    }
}
