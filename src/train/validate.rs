//! Validation after each epoch: minADE / minFDE over the candidates, ADE of the selected one, the σ²_s
//! distribution, the controller's stop agreement with the expert, BEV semantic IoU; and the route split.
use super::cache::Cache;
use super::config::TrainConfig;
use super::cache::Preprocessor;
use super::loss::{batch, loss_on, visible_mask, Batch, IGNORE};
use super::sampling::is_pull_away;
use crate::dataset::reader::{find_routes, Route};
use crate::dataset::BEV_CLASSES;
use crate::model::{DdimSampler, Model};
use crate::planning::{candidate_speed, mean_trajectory, median, quantile_sorted, sample_variance, trajectories, Planner, PlanningConfig, Trajectory};
use anyhow::{bail, Result};
use tch::{Device, Kind, Tensor};

/// One epoch's validation numbers.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Validation {
    pub min_ade: f64,
    pub min_fde: f64,
    pub selected_ade: f64,
    pub sigma2_s_mean: f64,
    pub sigma2_s_median: f64,
    pub sigma2_s_p90: f64,
    pub loss: f64,
    /// BEV semantic cross-entropy and mean IoU over the classes present, on the camera-visible pixels (models with
    /// the head, data with the labels).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bev_loss: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bev_miou: Option<f64>,
    /// The controller's stop decision, read the TF++ way (brake when the desired speed is under `brake_speed`):
    /// the label's Algorithm-1 speed against the desired speed from the selected candidate (the paper's), from the
    /// median over the candidates' speeds, and from the mean trajectory.
    pub stop: StopAgreement,
    pub stop_by_median: StopAgreement,
    pub stop_by_mean_trajectory: StopAgreement,
    /// Per validation frame, in the cache's order.
    #[serde(skip)]
    pub frame_speeds: Vec<FrameSpeeds>,
}

/// One validation frame's Algorithm 1 speeds (m/s) and the share of its candidates under the brake threshold.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameSpeeds {
    /// The measured ego speed the model was given (m/s).
    pub ego: f64,
    pub label: f64,
    pub selected: f64,
    pub median: f64,
    pub mean_trajectory: f64,
    pub under: f64,
    /// Algorithm 1's σ²_s over the frame's candidates ((m/s)²).
    pub sigma2_s: f64,
}

/// How often a selected candidate makes the controller brake where the expert stops, and drive where it drives.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct StopAgreement {
    /// Frames whose label speed is under the brake threshold.
    pub stop_frames: usize,
    /// Share of those where the selected candidate's speed is under it too (the controller brakes).
    pub stop_recall: Option<f64>,
    /// Share of all candidates under it on those frames (how unanimous the stop is).
    pub stop_candidates: Option<f64>,
    /// Mean selected-candidate speed on those frames (m/s); 0 for a perfect stop.
    pub stop_speed: Option<f64>,
    /// Share of the other frames where the selected candidate is at or above the threshold (the controller drives).
    pub go_recall: Option<f64>,
    /// Frames where the car stands and the expert pulls away ([`is_pull_away`]): the restarts a speed-conditioned
    /// planner tends to miss.
    pub pull_away_frames: usize,
    /// Share of those where the controller drives too.
    pub pull_away_recall: Option<f64>,
}

impl StopAgreement {
    /// From the frames, with `desired` picking the speed the controller is given (selected, median, ...).
    pub fn of(frames: &[FrameSpeeds], desired: impl Fn(&FrameSpeeds) -> f64, brake_speed: f64) -> Self {
        let (stops, goes): (Vec<&FrameSpeeds>, Vec<&FrameSpeeds>) = frames.iter().partition(|f| f.label < brake_speed);
        let pulls: Vec<&FrameSpeeds> = goes.iter().copied().filter(|f| is_pull_away(f.ego, f.label, brake_speed)).collect();
        let share = |v: &[&FrameSpeeds], f: &dyn Fn(&FrameSpeeds) -> f64| (!v.is_empty()).then(|| v.iter().map(|x| f(x)).sum::<f64>() / v.len() as f64);
        let drives = |f: &FrameSpeeds| (desired(f) >= brake_speed) as u8 as f64;
        Self {
            stop_frames: stops.len(),
            stop_recall: share(&stops, &|f| (desired(f) < brake_speed) as u8 as f64),
            stop_candidates: share(&stops, &|f| f.under),
            stop_speed: share(&stops, &desired),
            go_recall: share(&goes, &drives),
            pull_away_frames: pulls.len(),
            pull_away_recall: share(&pulls, &drives),
        }
    }
}

/// Per-class (intersection, union) pixel counts of a BEV prediction, visible pixels only.
pub fn bev_iou_counts(logits: &Tensor, labels: &Tensor, acc: &mut [(f64, f64); BEV_CLASSES]) {
    let pred = logits.argmax(1, false);
    let valid = labels.ne(IGNORE);
    for (c, a) in acc.iter_mut().enumerate() {
        let p = pred.eq(c as i64).logical_and(&valid);
        let t = labels.eq(c as i64);
        a.0 += f64::try_from(p.logical_and(&t).sum(Kind::Float)).unwrap_or(0.0);
        a.1 += f64::try_from(p.logical_or(&t).sum(Kind::Float)).unwrap_or(0.0);
    }
}

pub fn ade(a: &Trajectory, b: &Trajectory) -> (f64, f64) {
    let d: Vec<f64> = a.iter().zip(b).map(|(p, q)| ((p[0] - q[0]) as f64).hypot((p[1] - q[1]) as f64)).collect();
    (d.iter().sum::<f64>() / 8.0, d[7])
}

/// Validation: sample candidates per frame with DDIM and score them against the labels.
pub fn validate(model: &Model, val: &Cache, cfg: &TrainConfig, max_hits: f64) -> Result<Validation> {
    let dev = model.device;
    let n = val.len().min(cfg.val_frames);
    let sampler = DdimSampler::new(&model.net.schedule, cfg.val_steps, 0.0, model.net.config().diffusion.clip_sample)?;
    let mut planner = Planner::new(PlanningConfig { lambda: None, seed: cfg.seed, ..Default::default() });
    let (mut min_ade, mut min_fde, mut sel_ade, mut losses) = (0.0, 0.0, 0.0, 0.0);
    let mut frame_speeds = vec![];
    let brake_speed = planner.cfg.controller.brake_speed;
    let visible = visible_mask(dev);
    let (mut bev_loss, mut iou) = (None::<f64>, [(0.0, 0.0); BEV_CLASSES]);
    tch::manual_seed(cfg.seed as i64 + 7);
    let chunk = 8i64;
    let mut start = 0;
    while start < n {
        let idx: Vec<i64> = (start..(start + chunk).min(n)).collect();
        let b = batch(val, &idx, dev, max_hits, Some(&visible));
        tch::no_grad(|| -> Result<()> {
            let enc = model.net.encode(&b.image, &b.lidar, &b.tp, &b.speed, &b.command);
            let l = loss_on(model, &enc, &b, 1, cfg.metric_loss);
            losses += f64::try_from(&l.x0)? * idx.len() as f64;
            if let (Some(bl), Some(logits), Some(labels)) = (&l.bev, &l.bev_logits, &b.bev) {
                *bev_loss.get_or_insert(0.0) += f64::try_from(bl)? * idx.len() as f64;
                bev_iou_counts(logits, labels, &mut iou);
            }
            let c = model.net.sample(&enc.memory, cfg.val_candidates, &sampler, None);
            let c: Vec<f32> = Vec::try_from(c.to_device(Device::Cpu).flatten(0, -1))?;
            let labels: Vec<f32> = Vec::try_from(b.wps.to_device(Device::Cpu).flatten(0, -1))?;
            let ego: Vec<f32> = Vec::try_from(b.speed.to_device(Device::Cpu).flatten(0, -1))?;
            let per = (cfg.val_candidates * 16) as usize;
            for (f, label) in trajectories(&labels).enumerate() {
                let cands: Vec<Trajectory> = trajectories(&c[f * per..(f + 1) * per]).collect();
                let scores: Vec<(f64, f64)> = cands.iter().map(|t| ade(t, &label)).collect();
                min_ade += scores.iter().map(|s| s.0).fold(f64::MAX, f64::min);
                min_fde += scores.iter().map(|s| s.1).fold(f64::MAX, f64::min);
                let (sel, _) = planner.select(&cands);
                sel_ade += scores[sel.unwrap_or(0)].0;
                let sp: Vec<f64> = cands.iter().map(candidate_speed).collect();
                frame_speeds.push(FrameSpeeds {
                    ego: ego[f] as f64,
                    label: candidate_speed(&label),
                    selected: sp[sel.unwrap_or(0)],
                    median: median(&sp),
                    mean_trajectory: candidate_speed(&mean_trajectory(&cands)),
                    under: sp.iter().filter(|&&v| v < brake_speed).count() as f64 / sp.len() as f64,
                    sigma2_s: sample_variance(&sp),
                });
            }
            Ok(())
        })?;
        start += chunk;
    }
    let mut vars: Vec<f64> = frame_speeds.iter().map(|f| f.sigma2_s).collect();
    vars.sort_by(f64::total_cmp);
    let q = |p: f64| quantile_sorted(&vars, p);
    let nf = n as f64;
    let present: Vec<f64> = iou.iter().filter(|a| a.1 > 0.0).map(|a| a.0 / a.1).collect();
    let bev_miou = bev_loss.map(|_| present.iter().sum::<f64>() / present.len().max(1) as f64);
    Ok(Validation { min_ade: min_ade / nf, min_fde: min_fde / nf, selected_ade: sel_ade / nf, sigma2_s_mean: vars.iter().sum::<f64>() / nf, sigma2_s_median: q(0.5), sigma2_s_p90: q(0.9), loss: losses / nf, bev_loss: bev_loss.map(|l| l / nf), bev_miou, stop: StopAgreement::of(&frame_speeds, |f| f.selected, brake_speed), stop_by_median: StopAgreement::of(&frame_speeds, |f| f.median, brake_speed), stop_by_mean_trajectory: StopAgreement::of(&frame_speeds, |f| f.mean_trajectory, brake_speed), frame_speeds })
}

/// The training and validation routes of a config: `val_data`, or else every `val_every_nth_route`-th route of `data`.
pub fn split_routes(cfg: &TrainConfig) -> Result<(Vec<Route>, Vec<Route>)> {
    let mut routes = find_routes(&cfg.data, cfg.all_routes)?;
    let val_routes = if cfg.val_data.is_empty() {
        let nth = cfg.val_every_nth_route.clamp(2, routes.len().max(2));
        let (v, t): (Vec<_>, Vec<_>) = routes.into_iter().enumerate().partition(|(i, _)| i % nth == nth - 1);
        routes = t.into_iter().map(|x| x.1).collect();
        v.into_iter().map(|x| x.1).collect()
    } else {
        find_routes(&cfg.val_data, true)?
    };
    for r in &mut routes {
        r.stride = cfg.frame_stride;
    }
    if routes.is_empty() {
        bail!("no training routes under {:?} (TF++ uses only routes with results.json.gz score_composed == 100; --all-routes to relax)", cfg.data);
    }
    Ok((routes, val_routes))
}

/// `candidates` DDIM candidates for every frame of a batch, without gradients, as flat CPU values (frame-major,
/// 16 per candidate): what the offline probes score.
pub fn sample_flat(model: &Model, b: &Batch, candidates: i64, sampler: &DdimSampler) -> Result<Vec<f32>> {
    sample_flat_from(model, &lidar_features(model, b), &b.tp, &b.speed, &b.command, candidates, sampler)
}

/// The backbone's LiDAR features for a batch, without gradients: all the planner needs of the sensors.
pub fn lidar_features(model: &Model, b: &Batch) -> Tensor {
    tch::no_grad(|| model.net.backbone.forward(&b.image, &b.lidar).lidar_features)
}

/// [`sample_flat`] from the backbone's LiDAR features, computed once for a batch whose target point, speed or
/// command a probe rewrites (the backbone sees none of them).
pub fn sample_flat_from(model: &Model, lidar_features: &Tensor, tp: &Tensor, speed: &Tensor, command: &Tensor, candidates: i64, sampler: &DdimSampler) -> Result<Vec<f32>> {
    let c = tch::no_grad(|| {
        let memory = model.net.denoiser.frame_memory(model.net.memory_tokens(lidar_features, tp, speed, command));
        model.net.sample(&memory, candidates, sampler, None)
    });
    Ok(Vec::try_from(c.to_device(Device::Cpu).flatten(0, -1))?)
}

/// What the offline probes (`examples/speed_probe`, `examples/recovery_probe`) score on: the validation routes
/// `endfuser train` holds out of a dataset, preprocessed for a model's input size (with their camera-shift twins
/// when `shifted`), and the LiDAR count that normalises their BEVs.
pub struct HeldOut {
    pub routes: Vec<Route>,
    pub cache: Cache,
    pub max_hits: f64,
}

impl HeldOut {
    pub fn load(data_dir: &std::path::Path, image_hw: [i64; 2], shifted: bool) -> Result<Self> {
        Self::load_split(data_dir, image_hw, shifted, false)
    }

    /// Every route of `data_dir` (score 100), for a dataset no model trained on (e.g. a collection with a seed of
    /// its own), instead of only the held-out tenth.
    pub fn load_whole(data_dir: &std::path::Path, image_hw: [i64; 2], shifted: bool) -> Result<Self> {
        Self::load_split(data_dir, image_hw, shifted, true)
    }

    fn load_split(data_dir: &std::path::Path, image_hw: [i64; 2], shifted: bool, whole: bool) -> Result<Self> {
        let dirs = vec![data_dir.to_path_buf()];
        let cfg = TrainConfig { data: dirs.clone(), val_data: if whole { dirs } else { vec![] }, ..Default::default() };
        let (_, routes) = split_routes(&cfg)?;
        let cache = Cache::build_with(&routes, image_hw, cfg.jobs, "validation", shifted)?;
        Ok(Self { routes, cache, max_hits: Preprocessor::new(image_hw).max_hits() as f64 })
    }
}


#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stop_agreement_by_hand() {
        // (ego speed, label speed, selected speed, share of candidates under 0.4): two stops, one met; three goes,
        // two met, and two of them pull away from standing, one met.
        let f = [(0.0, 0.0, 0.1, 0.9), (1.0, 0.2, 1.5, 0.3), (0.0, 3.0, 2.8, 0.0), (5.0, 6.0, 0.5, 0.1), (0.05, 1.0, 0.2, 0.9)]
            .map(|(ego, label, selected, under)| FrameSpeeds { ego, label, selected, median: 9.0, mean_trajectory: 9.0, under, sigma2_s: 0.0 });
        let s = StopAgreement::of(&f, |f| f.selected, 0.4);
        assert_eq!(s.stop_frames, 2);
        assert_eq!(s.stop_recall, Some(0.5));
        assert!((s.stop_candidates.unwrap() - 0.6).abs() < 1e-12);
        assert!((s.stop_speed.unwrap() - 0.8).abs() < 1e-12);
        assert_eq!(s.go_recall, Some(2.0 / 3.0));
        assert_eq!((s.pull_away_frames, s.pull_away_recall), (2, Some(0.5)));
        assert_eq!(StopAgreement::of(&f[2..], |f| f.selected, 0.4).stop_recall, None);
        assert_eq!(StopAgreement::of(&f[..2], |f| f.selected, 0.4).pull_away_recall, None);
        // Another desired speed (9 m/s everywhere) is read from its own column: no stop is met.
        assert_eq!(StopAgreement::of(&f, |f| f.median, 0.4).stop_recall, Some(0.0));
    }
}
