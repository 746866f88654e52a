//! `endfuser train`: the DDPM x0 objective (paper Eq. 3, K = 100) on TF++-layout data, AdamW as TF++ uses it
//! (amsgrad, lr 3e-4, weight decay 0.01), seeded, with colour augmentation, per-epoch validation (minADE / minFDE
//! over the candidates, ADE of the selected one, the σ²_s distribution), checkpoints and resume.
//!
//! One forward of the backbone serves `noises_per_frame` noisy copies of the label (different k-independent noise,
//! one k per frame, as the sampler uses one step per frame): the backbone is the expensive part on a CPU.
pub mod adamw;
pub mod checkpoint;
pub mod data;

use crate::model::{Config, DdimSampler, Model};
use crate::planning::{candidate_speed, mean_trajectory, median, quantile_sorted, sample_variance, trajectories, Planner, PlanningConfig, Trajectory};
use anyhow::{bail, Context, Result};
use data::Cache;
use rand::{seq::SliceRandom, Rng};
use rand::SeedableRng;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;
use tch::{nn, Device, Kind, Tensor};

#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct TrainConfig {
    pub data: Vec<PathBuf>,
    /// Validation routes; when empty, every `val_every_nth_route`-th route of `data` is held out.
    pub val_data: Vec<PathBuf>,
    pub val_every_nth_route: usize,
    pub out: PathBuf,
    pub preset: String,
    pub epochs: usize,
    pub batch_size: i64,
    pub noises_per_frame: i64,
    pub lr: f64,
    pub weight_decay: f64,
    pub seed: u64,
    /// Colour augmentation: per-sample brightness and contrast jitter (± this fraction) and per-channel gain.
    pub color_jitter: f64,
    /// TF++ camera-shift augmentation (`augment_percentage`): the chance that a training frame is replaced by its
    /// `rgb_augmented/` twin, labels and LiDAR moved into the shifted frame. 0 turns it off (and then data without
    /// `rgb_augmented/` can be used).
    pub shift_augment: f64,
    /// Std (m/s) of Gaussian noise added to the ego-speed input of every training frame (clamped at 0; the labels
    /// stay). Against copycat: the expert's next speed is its current one, so a net that trusts the speed input keeps
    /// standing once stopped and, above the expert's 8 m/s, extrapolates into a speed runaway. With noise the input
    /// only hints at the speed and the image has to decide. 0 turns it off.
    pub speed_noise: f64,
    /// Initialise `backbone.*` from a TF++ checkpoint (safetensors, TF++ names).
    pub init_backbone: Option<PathBuf>,
    /// Stop (after a checkpoint) once this much wall time has passed; the run can be resumed.
    pub max_minutes: Option<f64>,
    /// Stop after this many optimiser steps (mid-epoch; no validation), for smoke runs and for checking that a
    /// retraining follows a logged run step for step.
    #[serde(default)]
    pub max_steps: Option<u64>,
    /// Frames used for validation each epoch (the first ones of the validation set).
    pub val_frames: i64,
    pub val_candidates: i64,
    pub val_steps: i64,
    /// Also train on routes whose expert score is below 100 (TF++ does not).
    pub all_routes: bool,
    pub jobs: usize,
    /// Keep an exponential moving average of the weights with this decay per step (0 = off). The EMA weights are
    /// validated (the raw ones too, as `val_raw`) and become `final.safetensors`; the raw ones are
    /// `final_raw.safetensors`. The raw run is the same as without EMA, step for step.
    #[serde(default)]
    pub ema_decay: f64,
    /// Weight of TF++'s auxiliary BEV semantic loss (cross-entropy over the 11 classes on the camera-visible BEV
    /// pixels, `bev_semantics/` labels) added to the x0 loss; 0 = off. The paper's backbone learns four such tasks
    /// next to planning; this is the one our data labels.
    #[serde(default)]
    pub bev_semantic_weight: f64,
    /// Extra copies per epoch of every pull-away frame (the car stands and the expert drives off; 63 of 12 653 in
    /// the lights recipe's data), against the missed restarts of a model that learned to stop; 0 = off.
    #[serde(default)]
    pub oversample_pull_away: usize,
    /// Extra copies per epoch of every turning frame ([`turn_frames`]: the target point `turn_min_deg` or more off
    /// the heading; 10 % of the wide-twin training frames at 30°), against the closed loop's missed turns, where
    /// the plan drops a turn while the target is still 45–75° off; 0 = off.
    #[serde(default)]
    pub oversample_turns: usize,
    #[serde(default = "default_turn_min_deg")]
    pub turn_min_deg: f64,
    /// Extra copies per epoch of the left-turning frames only (target `turn_min_deg` or more to the left), on top
    /// of `oversample_turns`: the data has about half as many left-turn frames as right-turn ones (210 / 402 at
    /// 30°+ in the wide-twin collection), and the closed loop misses left turns first; 0 = off.
    #[serde(default)]
    pub oversample_left_turns: usize,
    /// Extra copies per epoch of every frame where the expert stops for the vehicle ahead
    /// ([`vehicle_stop_frames`]), against the closed loop's vehicle collisions, most of which are the car creeping
    /// into a slow or standing leader; 0 = off.
    #[serde(default)]
    pub oversample_vehicle_stops: usize,
    /// Train on every `frame_stride`-th sample of each training route (1 = all; validation routes keep all): the
    /// cache holds every training frame (and its camera-shift twin) in memory.
    #[serde(default = "one")]
    pub frame_stride: usize,
    /// Leave out every frame whose first hazard is a red light within 10 m ([`red_light_frames`]). Where the
    /// lamps are hidden from the sensors (`--hide-light-heads`, the Table 1 world), those stops have no visible
    /// cause, and the closed loop creeps into junctions at 0.5–2 m/s under them and then misses the turn. Leaving
    /// them out did not mend that (stop 30: DS 31.4 against 39.5 on held-out seed 0), so it is off by default.
    #[serde(default)]
    pub drop_red_light_frames: bool,
    /// TF++'s MultiStepLR: the learning rate is multiplied by `lr_gamma` at the start of each of these epochs
    /// (counted from 0, as PyTorch's scheduler counts them), [30, 40] and 0.1 as in TF++.
    #[serde(default = "tfpp_lr_milestones")]
    pub lr_milestones: Vec<usize>,
    #[serde(default = "tfpp_lr_gamma")]
    pub lr_gamma: f64,
    /// With per-waypoint ranges (`diffusion.waypoint_ranges`), weigh each coordinate's squared x0 error by
    /// (its half-range / the global half-range)², so that the loss weighs metres as `lite`'s does. Without it the
    /// near waypoints, whose ranges are narrowest, dominate the loss. No effect without per-waypoint ranges.
    #[serde(default)]
    pub metric_loss: bool,
    /// The trainer as it was before stop 23, which wrote the shipped weights: libtorch's `nn::AdamW` (its moments
    /// cannot be saved, so `--resume` restarts them from zero) and the generators seeded once per run instead of
    /// once per epoch. `launch_scripts/train_lite.sh` uses it to rewrite `weights/lite.safetensors` bit for bit.
    #[serde(default)]
    pub libtorch_adamw: bool,
}

fn tfpp_lr_milestones() -> Vec<usize> {
    vec![30, 40]
}

fn one() -> usize {
    1
}

fn tfpp_lr_gamma() -> f64 {
    0.1
}

impl TrainConfig {
    /// The learning rate of (0-based) `epoch` under the step schedule: lr · gamma^(milestones ≤ epoch).
    pub fn lr_at_epoch(&self, epoch: usize) -> f64 {
        self.lr * self.lr_gamma.powi(self.lr_milestones.iter().filter(|&&m| m <= epoch).count() as i32)
    }
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            data: vec![],
            val_data: vec![],
            val_every_nth_route: 10,
            out: "runs/lite".into(),
            preset: "lite".into(),
            epochs: 10,
            batch_size: 16,
            noises_per_frame: 4,
            lr: 3e-4,
            weight_decay: 0.01,
            seed: 0,
            color_jitter: 0.2,
            shift_augment: 0.5,
            speed_noise: 1.0,
            init_backbone: None,
            max_minutes: None,
            max_steps: None,
            val_frames: 256,
            val_candidates: 128,
            val_steps: 2,
            all_routes: false,
            jobs: 2,
            ema_decay: 0.0,
            bev_semantic_weight: 0.0,
            oversample_pull_away: 0,
            oversample_turns: 0,
            turn_min_deg: default_turn_min_deg(),
            oversample_vehicle_stops: 0,
            frame_stride: 1,
            drop_red_light_frames: false,
            oversample_left_turns: 0,
            lr_milestones: tfpp_lr_milestones(),
            lr_gamma: tfpp_lr_gamma(),
            metric_loss: false,
            libtorch_adamw: false,
        }
    }
}

/// Training state saved next to every checkpoint.
#[derive(Debug, Clone, Default, serde::Serialize, serde::Deserialize)]
pub struct RunState {
    pub epoch: usize,
    pub step: u64,
    pub wall_s: f64,
}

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

/// A pull-away frame: the ego stands (under TF++'s standing-still speed) and the label's Algorithm 1 speed is at or
/// above the brake threshold.
pub fn is_pull_away(ego_speed: f64, label_speed: f64, brake_speed: f64) -> bool {
    ego_speed < crate::planning::creep::TFPP_STILL_SPEED && label_speed >= brake_speed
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

/// Algorithm 1's speed of each label trajectory in `waypoints` (N, 8, 2), m/s.
pub fn label_speeds(waypoints: &Tensor) -> Result<Vec<f64>> {
    let wps: Vec<f32> = Vec::try_from(waypoints.flatten(0, -1))?;
    Ok(trajectories(&wps).map(|t| candidate_speed(&t)).collect())
}

/// The pull-away frames ([`is_pull_away`]) among `speeds` (N, 1) and label `waypoints` (N, 8, 2).
pub fn pull_away_frames(speeds: &Tensor, waypoints: &Tensor, brake_speed: f64) -> Result<Vec<i64>> {
    let ego: Vec<f32> = Vec::try_from(speeds.flatten(0, -1))?;
    Ok(label_speeds(waypoints)?.into_iter().zip(ego).enumerate().filter(|(_, (l, v))| is_pull_away(*v as f64, *l, brake_speed)).map(|(i, _)| i as i64).collect())
}

fn default_turn_min_deg() -> f64 {
    30.0
}

/// Each target point's bearing off the heading, degrees, CARLA sign (positive right), from `target_points` (N, 2;
/// CARLA ego frame, x forward).
pub fn target_bearings_deg(target_points: &Tensor) -> Result<Vec<f64>> {
    let tp: Vec<f32> = Vec::try_from(target_points.flatten(0, -1))?;
    Ok(tp.chunks_exact(2).map(|p| (p[1] as f64).atan2(p[0] as f64).to_degrees()).collect())
}

/// The turning frames among `target_points` (N, 2; CARLA ego frame): those whose target bearing is `min_deg` or
/// more to either side.
pub fn turn_frames(target_points: &Tensor, min_deg: f64) -> Result<Vec<i64>> {
    frames_with_bearing(target_points, |b| b.abs() >= min_deg)
}

/// The left-turning frames: target bearing `min_deg` or more to the left (CARLA's negative y).
pub fn left_turn_frames(target_points: &Tensor, min_deg: f64) -> Result<Vec<i64>> {
    frames_with_bearing(target_points, |b| -b >= min_deg)
}

fn frames_with_bearing(target_points: &Tensor, keep: impl Fn(f64) -> bool) -> Result<Vec<i64>> {
    Ok(target_bearings_deg(target_points)?.into_iter().enumerate().filter(|&(_, b)| keep(b)).map(|(i, _)| i as i64).collect())
}

/// The frames where the expert stops for the vehicle ahead: the label's Algorithm 1 speed is under `brake_speed` and
/// the first hazard its measurements name ([`data::Situation`]) is `vehicle_hazard` (a red light, named first, wins).
/// `situations` are the frames' in order, `waypoints` their labels (N, 8, 2).
pub fn vehicle_stop_frames(situations: &[data::Situation], waypoints: &Tensor, brake_speed: f64) -> Result<Vec<i64>> {
    let speeds = label_speeds(waypoints)?;
    if speeds.len() != situations.len() {
        bail!("{} situations for {} label trajectories", situations.len(), speeds.len());
    }
    Ok(speeds
        .into_iter()
        .zip(situations)
        .enumerate()
        .filter(|(_, (l, s))| s.hazard == Some("vehicle_hazard") && *l < brake_speed)
        .map(|(i, _)| i as i64)
        .collect())
}

/// The frames whose first hazard ([`data::Situation`]) is `light_hazard`: a red light within 10 m of the expert.
pub fn red_light_frames(situations: &[data::Situation]) -> Vec<i64> {
    situations.iter().enumerate().filter(|(_, s)| s.hazard == Some("light_hazard")).map(|(i, _)| i as i64).collect()
}

/// `order` (frame indices below `frames`, repeats allowed) with every copy of the `dropped` frames taken out.
fn without_frames(mut order: Vec<i64>, dropped: &[i64], frames: i64) -> Vec<i64> {
    let mut keep = vec![true; frames as usize];
    dropped.iter().for_each(|&i| keep[i as usize] = false);
    order.retain(|&i| keep[i as usize]);
    order
}

/// One epoch's frame order before shuffling: every frame once, then for each `(frames, copies)` of `extras`,
/// `copies` more of each of those frames.
fn epoch_order(frames: i64, extras: &[(&[i64], usize)]) -> Vec<i64> {
    let extra = extras.iter().flat_map(|(idx, copies)| (0..*copies).flat_map(move |_| idx.iter().copied()));
    (0..frames).chain(extra).collect()
}

/// Colour augmentation on a float RGB batch (B, 3, H, W) in 0..255.
fn color_augment(img: &Tensor, amount: f64) -> Tensor {
    if amount <= 0.0 {
        return img.shallow_clone();
    }
    let (b, dev) = (img.size()[0], img.device());
    let u = |shape: &[i64]| Tensor::rand(shape, (Kind::Float, dev)) * (2.0 * amount) + (1.0 - amount);
    let brightness = u(&[b, 1, 1, 1]);
    let contrast = u(&[b, 1, 1, 1]);
    let gain = Tensor::rand([b, 3, 1, 1], (Kind::Float, dev)) * amount + (1.0 - amount / 2.0);
    let mean = img.mean_dim(&[1i64, 2, 3][..], true, Kind::Float);
    (((img - &mean) * contrast + &mean) * brightness * gain).clamp(0.0, 255.0)
}

/// The ego-speed input with N(0, std²) noise, clamped at 0 m/s (see `TrainConfig::speed_noise`).
fn noisy_speed(speed: &Tensor, std: f64) -> Tensor {
    if std <= 0.0 {
        return speed.shallow_clone();
    }
    (speed + speed.randn_like() * std).clamp_min(0.0)
}

struct Batch {
    image: Tensor,
    lidar: Tensor,
    tp: Tensor,
    speed: Tensor,
    wps: Tensor,
    /// (B, 256, 256) int64 BEV class ids, `IGNORE` outside the camera's view.
    bev: Option<Tensor>,
}

use crate::sim::bev::CLASSES as BEV_CLASSES;

/// Cross-entropy's ignore index: TF++ labels the BEV pixels outside the camera frustum −1 and ignores them.
const IGNORE: i64 = -100;

/// TF++'s `valid_bev_pixels` for our camera rig, (256, 256) bool.
fn visible_mask(dev: Device) -> Tensor {
    let cam = crate::sim::sensors::Camera::default();
    let m: Vec<u8> = crate::sim::bev::camera_visible(cam.fov_deg, cam.pos[0]).into_iter().map(u8::from).collect();
    let side = crate::sim::bev::SIDE as i64;
    Tensor::from_slice(&m).view([side, side]).to_kind(Kind::Bool).to_device(dev)
}

/// Cross-entropy targets from u8 class ids: int64, `IGNORE` where the camera does not see.
fn bev_targets(labels: &Tensor, visible: &Tensor) -> Tensor {
    labels.to_kind(Kind::Int64).where_scalarother(visible, IGNORE)
}

fn batch(c: &Cache, idx: &[i64], dev: Device, max_hits: f64, visible: Option<&Tensor>) -> Batch {
    let i = Tensor::from_slice(idx);
    let bev = match (&c.bev_labels, visible) {
        (Some(l), Some(v)) => Some(bev_targets(&l.index_select(0, &i).to_device(dev), v)),
        _ => None,
    };
    Batch {
        image: c.images.index_select(0, &i).to_device(dev).to_kind(Kind::Float),
        lidar: (c.bevs.index_select(0, &i).to_kind(Kind::Float) / max_hits).to_device(dev),
        tp: c.target_points.index_select(0, &i).to_device(dev),
        speed: c.speeds.index_select(0, &i).to_device(dev),
        wps: c.waypoints.index_select(0, &i).to_device(dev),
        bev,
    }
}

/// A batch's losses: the x0 loss (one k per frame, `m` noises per frame) and, when the batch has BEV labels and the
/// model the head, the BEV semantic cross-entropy.
struct Losses {
    x0: Tensor,
    bev: Option<Tensor>,
    /// BEV logits (B, 11, 256, 256), kept for validation metrics.
    bev_logits: Option<Tensor>,
}

impl Losses {
    fn total(&self, bev_weight: f64) -> Tensor {
        match &self.bev {
            Some(b) if bev_weight > 0.0 => &self.x0 + b * bev_weight,
            _ => self.x0.shallow_clone(),
        }
    }
}

fn loss(model: &Model, b: &Batch, m: i64, metric: bool) -> Losses {
    loss_on(model, &model.net.encode(&b.image, &b.lidar, &b.tp, &b.speed), b, m, metric)
}

/// [`loss`] on a batch already encoded (validation samples candidates from the same encoding).
fn loss_on(model: &Model, enc: &crate::model::FrameEncoding, b: &Batch, m: i64, metric: bool) -> Losses {
    let net = &model.net;
    let bsz = b.wps.size()[0];
    let dev = b.wps.device();
    let k = Tensor::randint(net.schedule.train_steps() as i64, [bsz], (Kind::Int64, dev));
    let x0 = net.normalize(&b.wps).repeat_interleave_self_int(m, Some(0), None);
    let eps = Tensor::randn(x0.size(), (Kind::Float, dev));
    let x_t = net.schedule.add_noise(&x0, &eps, &k.repeat_interleave_self_int(m, Some(0), None));
    let pred = net.predict_x0(&enc.memory, &x_t, &k);
    let sq = (pred - x0).square();
    let x0_loss = match if metric { net.metric_loss_weights(dev) } else { None } {
        Some(w) => (sq * w).mean(Kind::Float),
        None => sq.mean(Kind::Float),
    };
    let bev_logits = b.bev.as_ref().and_then(|_| net.bev_semantic_logits(&enc.backbone.lidar_features));
    let bev = bev_logits.as_ref().zip(b.bev.as_ref()).map(|(l, t)| l.cross_entropy_loss::<Tensor>(t, None, tch::Reduction::Mean, IGNORE, 0.0));
    Losses { x0: x0_loss, bev, bev_logits }
}

/// Per-class (intersection, union) pixel counts of a BEV prediction, visible pixels only.
fn bev_iou_counts(logits: &Tensor, labels: &Tensor, acc: &mut [(f64, f64); BEV_CLASSES]) {
    let pred = logits.argmax(1, false);
    let valid = labels.ne(IGNORE);
    for (c, a) in acc.iter_mut().enumerate() {
        let p = pred.eq(c as i64).logical_and(&valid);
        let t = labels.eq(c as i64);
        a.0 += f64::try_from(p.logical_and(&t).sum(Kind::Float)).unwrap_or(0.0);
        a.1 += f64::try_from(p.logical_or(&t).sum(Kind::Float)).unwrap_or(0.0);
    }
}

fn ade(a: &[[f32; 2]; 8], b: &[[f32; 2]; 8]) -> (f64, f64) {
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
            let enc = model.net.encode(&b.image, &b.lidar, &b.tp, &b.speed);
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
pub fn split_routes(cfg: &TrainConfig) -> Result<(Vec<data::Route>, Vec<data::Route>)> {
    let mut routes = data::find_routes(&cfg.data, cfg.all_routes)?;
    let val_routes = if cfg.val_data.is_empty() {
        let nth = cfg.val_every_nth_route.clamp(2, routes.len().max(2));
        let (v, t): (Vec<_>, Vec<_>) = routes.into_iter().enumerate().partition(|(i, _)| i % nth == nth - 1);
        routes = t.into_iter().map(|x| x.1).collect();
        v.into_iter().map(|x| x.1).collect()
    } else {
        data::find_routes(&cfg.val_data, true)?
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
fn sample_flat(model: &Model, b: &Batch, candidates: i64, sampler: &DdimSampler) -> Result<Vec<f32>> {
    sample_flat_from(model, &lidar_features(model, b), &b.tp, &b.speed, candidates, sampler)
}

/// The backbone's LiDAR features for a batch, without gradients: all the planner needs of the sensors.
fn lidar_features(model: &Model, b: &Batch) -> Tensor {
    tch::no_grad(|| model.net.backbone.forward(&b.image, &b.lidar).lidar_features)
}

/// [`sample_flat`] from the backbone's LiDAR features, computed once for a batch whose target point or speed a
/// probe rewrites (the backbone sees neither).
fn sample_flat_from(model: &Model, lidar_features: &Tensor, tp: &Tensor, speed: &Tensor, candidates: i64, sampler: &DdimSampler) -> Result<Vec<f32>> {
    let c = tch::no_grad(|| {
        let memory = model.net.denoiser.frame_memory(model.net.memory_tokens(lidar_features, tp, speed));
        model.net.sample(&memory, candidates, sampler, None)
    });
    Ok(Vec::try_from(c.to_device(Device::Cpu).flatten(0, -1))?)
}

/// What the offline probes (`examples/speed_probe`, `examples/recovery_probe`) score on: the validation routes
/// `endfuser train` holds out of a dataset, preprocessed for a model's input size (with their camera-shift twins
/// when `shifted`), and the LiDAR count that normalises their BEVs.
pub struct HeldOut {
    pub routes: Vec<data::Route>,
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
        Ok(Self { routes, cache, max_hits: data::Preprocessor::new(image_hw).max_hits() as f64 })
    }
}

/// The copycat probe: the mean Algorithm-1 speed of `candidates` DDIM candidates over the first `frames` validation
/// frames with the ego-speed input set to each of `speeds` (m/s), whatever the frame's real speed. The expert
/// (IDM towards ≤ 8 m/s, ≤ 2 m/s² up) plans to speed up from a standstill on a free road and to slow down above
/// 8 m/s; a planner that copies its speed input plans the input back. Returns (input, mean planned speed) pairs.
pub fn speed_response(model: &Model, val: &Cache, frames: i64, candidates: i64, steps: i64, speeds: &[f64], max_hits: f64) -> Result<Vec<(f64, f64)>> {
    let n = val.len().min(frames);
    let sampler = DdimSampler::new(&model.net.schedule, steps, 0.0, model.net.config().diffusion.clip_sample)?;
    // The backbone does not see the speed: its features (and the target points) once per batch, for every speed.
    let batches: Vec<(Tensor, Tensor, Tensor)> = (0..n)
        .step_by(8)
        .map(|start| {
            let idx: Vec<i64> = (start..(start + 8).min(n)).collect();
            let b = batch(val, &idx, model.device, max_hits, None);
            (lidar_features(model, &b), b.tp.shallow_clone(), b.speed.shallow_clone())
        })
        .collect();
    let mut out = vec![];
    for &v in speeds {
        tch::manual_seed(11);
        let mut planned = 0.0;
        for (features, tp, speed) in &batches {
            let c = sample_flat_from(model, features, tp, &speed.full_like(v), candidates, &sampler)?;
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
            plans.push(frame_means(&sample_flat_from(model, &features, &r.apply(&b.tp), &b.speed, candidates, &sampler)?, candidates));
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

/// An exponential moving average of a VarStore's weights, `shadow ← decay · shadow + (1 − decay) · weights` after
/// every optimiser step (Polyak averaging, as diffusion models are usually shipped). Starts as a copy.
pub struct Ema {
    pub decay: f64,
    /// (shadow, live) tensor pairs, matched by variable name.
    pairs: Vec<(Tensor, Tensor)>,
}

impl Ema {
    /// Track `live` in `shadow` (same variable names), copying `live` into `shadow` first unless `keep_shadow`.
    pub fn new(shadow: &nn::VarStore, live: &nn::VarStore, decay: f64, keep_shadow: bool) -> Result<Self> {
        let (sv, lv) = (shadow.variables(), live.variables());
        let mut names: Vec<&String> = lv.keys().collect();
        names.sort();
        let mut pairs = vec![];
        for n in names {
            let s = sv.get(n).with_context(|| format!("EMA: no shadow for `{n}`"))?;
            pairs.push((s.shallow_clone(), lv[n].shallow_clone()));
        }
        let ema = Self { decay, pairs };
        if !keep_shadow {
            tch::no_grad(|| ema.pairs.iter().for_each(|(s, l)| s.shallow_clone().copy_(l)));
        }
        Ok(ema)
    }

    pub fn update(&self) {
        tch::no_grad(|| {
            for (s, l) in &self.pairs {
                if s.is_floating_point() {
                    let _ = s.shallow_clone().lerp_(l, 1.0 - self.decay);
                } else {
                    s.shallow_clone().copy_(l);
                }
            }
        });
    }
}

/// The trainer's AdamW: ours, whose moments are saved with the checkpoint, or libtorch's (`--libtorch-adamw`).
enum Optimizer {
    Saved(adamw::AdamW),
    Libtorch(nn::Optimizer),
}

impl Optimizer {
    fn set_lr(&mut self, lr: f64) {
        match self {
            Self::Saved(o) => o.lr = lr,
            Self::Libtorch(o) => o.set_lr(lr),
        }
    }

    fn backward_step(&mut self, loss: &Tensor) {
        match self {
            Self::Saved(o) => o.backward_step(loss),
            Self::Libtorch(o) => o.backward_step(loss),
        }
    }
}

/// Train; returns the path of the final weights.
pub fn train(cfg: &TrainConfig, device: Device, resume: bool) -> Result<PathBuf> {
    // Checked before the caches are built (minutes), not when the epoch order is made.
    if cfg.oversample_turns + cfg.oversample_left_turns > 0 && !(0.0..=180.0).contains(&cfg.turn_min_deg) {
        bail!("turn_min_deg is {}°: a target bearing threshold must lie in 0..=180", cfg.turn_min_deg);
    }
    let t0 = Instant::now();
    std::fs::create_dir_all(&cfg.out).with_context(|| format!("creating {}", cfg.out.display()))?;
    let ckpt = cfg.out.join("checkpoint.safetensors");
    let state_path = cfg.out.join(checkpoint::STATE_FILE);
    if let Some(what) = checkpoint::recover(&cfg.out)? {
        log::warn!("{}: {what}", cfg.out.display());
    }
    let (mut model, mut state) = if resume && ckpt.exists() {
        let st: RunState = serde_json::from_str(&std::fs::read_to_string(&state_path).with_context(|| format!("reading {}", state_path.display()))?)?;
        log::info!("resuming from {} (epoch {}, step {})", ckpt.display(), st.epoch, st.step);
        (Model::load(&ckpt, device)?, st)
    } else {
        let mc = Config::preset(&cfg.preset).with_context(|| format!("unknown preset `{}` (have {:?})", cfg.preset, Config::PRESETS))?;
        let m = Model::new_init(&mc, device, cfg.seed as i64)?;
        if let Some(b) = &cfg.init_backbone {
            m.load_backbone(b)?;
        }
        (m, RunState::default())
    };
    // The EMA copy; made before the training seed is set, so that the raw run is the same with and without it.
    let ema_ckpt = cfg.out.join("checkpoint_ema.safetensors");
    let ema = if cfg.ema_decay > 0.0 {
        let resumed = resume && ema_ckpt.exists();
        let shadow = if resumed { Model::load(&ema_ckpt, device)? } else { Model::new_init(model.net.config(), device, cfg.seed as i64)? };
        let e = Ema::new(&shadow.vs, &model.vs, cfg.ema_decay, resumed)?;
        Some((shadow, e))
    } else {
        None
    };
    std::fs::write(cfg.out.join("train_config.yaml"), serde_yaml::to_string(cfg)?)?;
    // Data: held-out validation routes, then both caches through the inference preprocessing.
    let (routes, val_routes) = split_routes(cfg)?;
    let hw = model.net.config().backbone.image_size;
    let train_set = Cache::build_with(&routes, hw, cfg.jobs, "train", cfg.shift_augment > 0.0)?;
    let val_set = Cache::build(&val_routes, hw, cfg.jobs, "validation")?;
    let max_hits = data::Preprocessor::new(hw).max_hits() as f64;
    // The BEV semantic loss needs the head and the labels; asking for it without either is an error, not a no-op.
    let visible = (cfg.bev_semantic_weight > 0.0).then(|| visible_mask(device));
    if visible.is_some() {
        if !model.net.config().aux.bev_semantic {
            bail!("--bev-semantic-weight {} but preset `{}` has no BEV semantic head (aux.bev_semantic); pass --bev-semantic-weight 0", cfg.bev_semantic_weight, cfg.preset);
        }
        if train_set.bev_labels.is_none() {
            bail!("--bev-semantic-weight {} but some training frames under {:?} have no bev_semantics/ label (collected before the labels existed?); recollect or pass --bev-semantic-weight 0", cfg.bev_semantic_weight, cfg.data);
        }
    }
    log::info!("{} training frames from {} routes, {} validation frames from {} routes", train_set.len(), routes.len(), val_set.len(), val_routes.len());

    let opt_path = cfg.out.join("optimizer.safetensors");
    let mut opt = if cfg.libtorch_adamw {
        if state.step > 0 {
            log::warn!("--libtorch-adamw: AdamW's moments start from zero on resume");
        }
        Optimizer::Libtorch(adamw::libtorch(&model.vs, cfg.lr, cfg.weight_decay)?)
    } else {
        let mut o = adamw::AdamW::new(&model.vs, cfg.lr, cfg.weight_decay);
        if state.step > 0 {
            if opt_path.exists() {
                o.load(&opt_path)?;
            } else {
                log::warn!("{} is missing (a checkpoint from before it was saved): AdamW's moments start from zero", opt_path.display());
            }
        }
        Optimizer::Saved(o)
    };
    // Both generators from (seed, epoch). The pre-stop-23 stream (--libtorch-adamw) seeds them once here and draws
    // on across epochs.
    let seed_epoch = |epoch: usize| {
        tch::manual_seed(cfg.seed as i64 + epoch as i64);
        rand_chacha::ChaCha8Rng::seed_from_u64(cfg.seed.wrapping_add(epoch as u64))
    };
    let mut rng = seed_epoch(state.epoch);
    // The log continues the checkpoint's (rows logged after it are logged again), or starts afresh.
    let metrics_path = cfg.out.join("metrics.jsonl");
    if state.step > 0 {
        let dropped = checkpoint::trim_log(&metrics_path, state.step)?;
        if dropped > 0 {
            log::info!("{}: dropped {dropped} rows logged after the checkpoint", metrics_path.display());
        }
    } else if metrics_path.exists() {
        std::fs::remove_file(&metrics_path).with_context(|| format!("removing {}", metrics_path.display()))?;
    }
    let mut metrics = std::fs::OpenOptions::new().create(true).append(true).open(&metrics_path)?;
    // Each oversampled list is found only when its copies are asked for.
    let oversampled = |copies: usize, what: &str, find: &dyn Fn() -> Result<Vec<i64>>| -> Result<Vec<i64>> {
        if copies == 0 {
            return Ok(vec![]);
        }
        let frames = find()?;
        log::info!("{} {what}, each {copies} more times per epoch", frames.len());
        Ok(frames)
    };
    let (plain, brake_speed) = (|t: &Tensor| t.narrow(0, 0, train_set.frames), PlanningConfig::default().controller.brake_speed);
    let pull_aways = oversampled(cfg.oversample_pull_away, "pull-away frames", &|| pull_away_frames(&plain(&train_set.speeds), &plain(&train_set.waypoints), brake_speed))?;
    let turns = oversampled(cfg.oversample_turns, &format!("turning frames (target {}° or more off)", cfg.turn_min_deg), &|| turn_frames(&plain(&train_set.target_points), cfg.turn_min_deg))?;
    let left_turns = oversampled(cfg.oversample_left_turns, &format!("left-turning frames (target {}° or more to the left)", cfg.turn_min_deg), &|| left_turn_frames(&plain(&train_set.target_points), cfg.turn_min_deg))?;
    let vehicle_stops = oversampled(cfg.oversample_vehicle_stops, "frames where the expert stops for a vehicle", &|| vehicle_stop_frames(&train_set.situations, &plain(&train_set.waypoints), brake_speed))?;
    let mut epoch_frames = epoch_order(train_set.len(), &[(&pull_aways, cfg.oversample_pull_away), (&turns, cfg.oversample_turns), (&left_turns, cfg.oversample_left_turns), (&vehicle_stops, cfg.oversample_vehicle_stops)]);
    if cfg.drop_red_light_frames {
        let dropped = red_light_frames(&train_set.situations);
        log::info!("leaving out {} red-light frames (a red light within 10 m) of {}", dropped.len(), train_set.len());
        epoch_frames = without_frames(epoch_frames, &dropped, train_set.len());
    }
    let steps_per_epoch = epoch_frames.len().div_ceil(cfg.batch_size as usize);
    let wall0 = state.wall_s;
    let steps_spent = |step: u64| cfg.max_steps.is_some_and(|m| step >= m);
    while state.epoch < cfg.epochs {
        // Both generators restart from (seed, epoch) every epoch, so that a resumed run (weights, AdamW's moments
        // and this) continues bit for bit the run that stopped.
        if !cfg.libtorch_adamw {
            rng = seed_epoch(state.epoch);
        }
        let lr = cfg.lr_at_epoch(state.epoch);
        if lr != cfg.lr {
            log::info!("epoch {}: learning rate {lr:.1e}", state.epoch + 1);
        }
        opt.set_lr(lr);
        let mut order = epoch_frames.clone();
        order.shuffle(&mut rng);
        let bar = indicatif::ProgressBar::new(steps_per_epoch as u64);
        bar.set_style(indicatif::ProgressStyle::with_template(&format!("epoch {}/{} {{bar:40}} {{pos}}/{{len}} {{elapsed_precise}} eta {{eta}} {{msg}}", state.epoch + 1, cfg.epochs)).unwrap());
        let (mut sum, mut bev_sum, mut count) = (0.0, 0.0, 0usize);
        for idx in order.chunks(cfg.batch_size as usize) {
            // Swap frames for their camera-shift twins (stored `frames` rows further on) with chance `shift_augment`.
            let idx: Vec<i64> = idx.iter().map(|&i| if train_set.has_shifted && rng.gen_bool(cfg.shift_augment.min(1.0)) { i + train_set.frames } else { i }).collect();
            let mut b = batch(&train_set, &idx, device, max_hits, visible.as_ref());
            b.image = color_augment(&b.image, cfg.color_jitter);
            b.speed = noisy_speed(&b.speed, cfg.speed_noise);
            let parts = loss(&model, &b, cfg.noises_per_frame, cfg.metric_loss);
            let l = parts.total(cfg.bev_semantic_weight);
            opt.backward_step(&l);
            if let Some((_, e)) = &ema {
                e.update();
            }
            let total = f64::try_from(&l)?;
            if !total.is_finite() {
                bail!("loss became {total} at step {}", state.step);
            }
            // `loss` stays the x0 loss (comparable with runs without the auxiliary head); the BEV loss is logged apart.
            let lv = f64::try_from(&parts.x0)?;
            sum += lv;
            if let Some(bl) = &parts.bev {
                bev_sum += f64::try_from(bl)?;
            }
            count += 1;
            state.step += 1;
            bar.inc(1);
            if count % 10 == 0 {
                bar.set_message(format!("loss {:.4}", sum / count as f64));
                let mut row = serde_json::json!({"kind": "train", "epoch": state.epoch, "step": state.step, "loss": sum / count as f64, "wall_s": wall0 + t0.elapsed().as_secs_f64()});
                if parts.bev.is_some() {
                    row["bev_loss"] = serde_json::json!(bev_sum / count as f64);
                }
                writeln!(metrics, "{row}")?;
            }
            if steps_spent(state.step) {
                break;
            }
        }
        bar.finish();
        if steps_spent(state.step) {
            log::warn!("stopping at step {} (--max-steps)", state.step);
            break;
        }
        state.epoch += 1;
        // The EMA first: `validate` reseeds, so the raw validation leaves the RNG as a run without EMA does.
        let v_ema = ema.as_ref().map(|(m, _)| validate(m, &val_set, cfg, max_hits)).transpose()?;
        let v = validate(&model, &val_set, cfg, max_hits)?;
        state.wall_s = wall0 + t0.elapsed().as_secs_f64();
        let log_val = |what: &str, v: &Validation| {
            let bev = v.bev_loss.zip(v.bev_miou).map(|(l, m)| format!(", BEV CE {l:.3}, BEV mIoU {m:.3}")).unwrap_or_default();
            log::info!("epoch {}{what}: train loss {:.4}, val loss {:.4}, minADE {:.3} m, minFDE {:.3} m, selected ADE {:.3} m, σ²_s mean {:.3}{bev}", state.epoch, sum / count.max(1) as f64, v.loss, v.min_ade, v.min_fde, v.selected_ade, v.sigma2_s_mean)
        };
        log_val(if v_ema.is_some() { " (raw weights)" } else { "" }, &v);
        // `val` is what final.safetensors will hold: the EMA when there is one, with the raw weights as `val_raw`.
        let mut row = serde_json::json!({"kind": "val", "epoch": state.epoch, "step": state.step, "train_loss": sum / count.max(1) as f64, "val": v_ema.as_ref().unwrap_or(&v), "wall_s": state.wall_s});
        if visible.is_some() {
            row["train_bev_loss"] = serde_json::json!(bev_sum / count.max(1) as f64);
        }
        if let Some(ve) = &v_ema {
            log_val(" (EMA weights)", ve);
            row["val_raw"] = serde_json::json!(v);
        }
        writeln!(metrics, "{row}")?;
        checkpoint::commit(&cfg.out, &state, |dir| {
            let staged = |p: &Path| dir.join(p.file_name().expect("checkpoint paths name files"));
            model.save(&staged(&ckpt))?;
            if let Optimizer::Saved(o) = &opt {
                o.save(&staged(&opt_path))?;
            }
            if let Some((m, _)) = &ema {
                m.save(&staged(&ema_ckpt))?;
            }
            Ok(())
        })?;
        if cfg.max_minutes.is_some_and(|m| t0.elapsed().as_secs_f64() > m * 60.0) {
            log::warn!("stopping after epoch {} at the {} min budget (resume with --resume)", state.epoch, cfg.max_minutes.unwrap());
            break;
        }
    }
    let last = cfg.out.join("final.safetensors");
    match &ema {
        Some((m, _)) => {
            m.save(&last)?;
            model.save(&cfg.out.join("final_raw.safetensors"))?;
        }
        None => model.save(&last)?,
    }
    let _ = &mut model;
    Ok(last)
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
    fn step_schedule_by_hand() {
        // TF++: 3e-4 for epochs 0-29, 3e-5 for 30-39, 3e-6 from 40 on.
        let cfg = TrainConfig::default();
        for (e, lr) in [(0, 3e-4), (29, 3e-4), (30, 3e-5), (39, 3e-5), (40, 3e-6), (45, 3e-6)] {
            assert!((cfg.lr_at_epoch(e) - lr).abs() < 1e-12, "epoch {e}: {} vs {lr}", cfg.lr_at_epoch(e));
        }
        // Milestones in any order; a repeated milestone drops twice, as PyTorch's Counter of milestones does.
        let cfg = TrainConfig { lr: 1.0, lr_milestones: vec![7, 2, 7], lr_gamma: 0.5, ..Default::default() };
        assert_eq!([1, 2, 6, 7].map(|e| cfg.lr_at_epoch(e)), [1.0, 0.5, 0.5, 0.125]);
    }

    #[test]
    fn recovery_gain_by_hand() {
        // y = 0.5·x exactly, then (1, 1) and (2, 0): (1·1 + 2·0) / (1 + 4) = 0.2. No x → NaN, not a fake 0.
        assert!((gain_through_origin(&[(2.0, 1.0), (-4.0, -2.0)]) - 0.5).abs() < 1e-12);
        assert!((gain_through_origin(&[(1.0, 1.0), (2.0, 0.0)]) - 0.2).abs() < 1e-12);
        assert!(gain_through_origin(&[(0.0, 3.0)]).is_nan());
    }

    #[test]
    fn ema_starts_as_a_copy_and_moves_by_one_minus_decay_per_step() {
        let (live, shadow) = (nn::VarStore::new(Device::Cpu), nn::VarStore::new(Device::Cpu));
        let w = live.root().var("w", &[2], nn::Init::Const(0.0));
        tch::no_grad(|| w.shallow_clone().copy_(&Tensor::from_slice(&[1.0f32, 2.0])));
        let _ = shadow.root().var("w", &[2], nn::Init::Const(-7.0));
        let ema = Ema::new(&shadow, &live, 0.9, false).unwrap();
        let get = || Vec::<f32>::try_from(&shadow.variables()["w"]).unwrap();
        assert_eq!(get(), vec![1.0, 2.0], "starts as a copy of the live weights");
        tch::no_grad(|| w.shallow_clone().copy_(&Tensor::from_slice(&[3.0f32, 4.0])));
        ema.update();
        // By hand: 0.9 · [1, 2] + 0.1 · [3, 4] = [1.2, 2.2], then 0.9 · [1.2, 2.2] + 0.1 · [3, 4] = [1.38, 2.38].
        let g = get();
        assert!((g[0] - 1.2).abs() < 1e-6 && (g[1] - 2.2).abs() < 1e-6, "{g:?}");
        ema.update();
        let g = get();
        assert!((g[0] - 1.38).abs() < 1e-6 && (g[1] - 2.38).abs() < 1e-6, "{g:?}");
        assert_eq!(Vec::<f32>::try_from(&w).unwrap(), vec![3.0, 4.0], "the live weights are untouched");
        // A resumed shadow is kept, not overwritten; a missing name is an error that names it.
        let kept = Ema::new(&shadow, &live, 0.9, true).unwrap();
        drop(kept);
        assert!((get()[0] - 1.38).abs() < 1e-6);
        let _ = live.root().var("extra", &[1], nn::Init::Const(0.0));
        let err = Ema::new(&shadow, &live, 0.9, false).err().unwrap().to_string();
        assert!(err.contains("extra"), "{err}");
    }

    #[test]
    fn the_bev_loss_ignores_what_the_camera_does_not_see() {
        let visible = visible_mask(Device::Cpu);
        // Labels: class 1 (road) everywhere. Logits: confidently right (class 1) on visible pixels, confidently wrong
        // (class 9) elsewhere. Only visible pixels count, so the loss is that of a right answer at margin 10:
        // −log(e¹⁰ / (e¹⁰ + 10)) = log(1 + 10 e⁻¹⁰) ≈ 4.54e-4.
        let labels = Tensor::ones([2, 256, 256], (Kind::Uint8, Device::Cpu));
        let t = bev_targets(&labels, &visible);
        let hot = |c: i64| Tensor::zeros([2, 11, 256, 256], (Kind::Float, Device::Cpu)).index_fill(1, &Tensor::from_slice(&[c]), 10.0);
        let v = visible.to_kind(Kind::Float).view([1, 1, 256, 256]);
        let logits: Tensor = hot(1) * &v + hot(9) * (v.ones_like() - &v);
        let l = f64::try_from(logits.cross_entropy_loss::<Tensor>(&t, None, tch::Reduction::Mean, IGNORE, 0.0)).unwrap();
        let want = (1.0 + 10.0 * (-10f64).exp()).ln();
        assert!((l - want).abs() < 1e-6, "{l} vs {want}");
        // With the camera mask off, the wrong pixels count too.
        let all = bev_targets(&labels, &visible.ones_like());
        let l_all = f64::try_from(logits.cross_entropy_loss::<Tensor>(&all, None, tch::Reduction::Mean, IGNORE, 0.0)).unwrap();
        assert!(l_all > 5.0, "{l_all}");
        // IoU bookkeeping: perfect on the visible pixels → class 1 IoU 1, no other class present.
        let mut acc = [(0.0, 0.0); BEV_CLASSES];
        bev_iou_counts(&logits, &t, &mut acc);
        assert_eq!(acc[1].0, acc[1].1);
        assert!(acc.iter().enumerate().all(|(c, a)| c == 1 || a.1 == 0.0), "{acc:?}");
    }

    #[test]
    fn pull_away_frames_by_hand() {
        // Three frames: standing with a label that drives off (wp1 → wp3 covers 1 m: 2 m/s), standing with a
        // label that stays, moving with one that drives off.
        let go: Vec<f32> = (0..8).flat_map(|w| [0.5 * w as f32, 0.0]).collect();
        let stay = vec![0.0f32; 16];
        let wps = Tensor::from_slice(&[go.clone(), stay, go].concat()).view([3, 8, 2]);
        let speeds = Tensor::from_slice(&[0.0f32, 0.05, 3.0]).view([3, 1]);
        assert_eq!(pull_away_frames(&speeds, &wps, 0.4).unwrap(), vec![0]);
        assert_eq!(epoch_order(4, &[(&[0, 2], 2)]), vec![0, 1, 2, 3, 0, 2, 0, 2]);
        assert_eq!(epoch_order(4, &[(&[0, 2], 0)]), vec![0, 1, 2, 3]);
        assert_eq!(epoch_order(4, &[(&[0], 1), (&[3], 2)]), vec![0, 1, 2, 3, 0, 3, 3]);
        assert_eq!(without_frames(vec![0, 1, 2, 3, 0, 3, 3], &[3, 1], 4), vec![0, 2, 0]);
        assert_eq!(without_frames(vec![0, 1, 2], &[], 3), vec![0, 1, 2]);
    }

    #[test]
    fn turn_frames_by_hand() {
        // Bearings (CARLA, y right): 0°, 45° right, 29.7° left (atan(0.57)), 30.3° left (atan(0.585)), 120° left
        // (behind), 90° right.
        let tp = Tensor::from_slice(&[20.0f32, 0.0, 10.0, 10.0, 10.0, -5.7, 10.0, -5.85, -5.0, -8.66, 0.0, 3.0]).view([6, 2]);
        assert_eq!(turn_frames(&tp, 30.0).unwrap(), vec![1, 3, 4, 5]);
        assert_eq!(turn_frames(&tp, 50.0).unwrap(), vec![4, 5]);
        assert_eq!(left_turn_frames(&tp, 30.0).unwrap(), vec![3, 4]);
        assert_eq!(left_turn_frames(&tp, 130.0).unwrap(), Vec::<i64>::new());
    }

    #[test]
    fn vehicle_stop_frames_by_hand() {
        // Four frames: a stop for a vehicle, a stop for a red light with a vehicle ahead too (the light is named
        // first), driving with a vehicle ahead (wp1 → wp3 covers 1 m: 2 m/s), a stop with no hazard.
        let go: Vec<f32> = (0..8).flat_map(|w| [0.5 * w as f32, 0.0]).collect();
        let stay = vec![0.0f32; 16];
        let wps = Tensor::from_slice(&[stay.clone(), stay.clone(), go, stay].concat()).view([4, 8, 2]);
        let m = |flags: &[&str]| data::Situation::of(&serde_json::Value::Object(flags.iter().map(|k| (k.to_string(), true.into())).collect()));
        let sits = [m(&["vehicle_hazard"]), m(&["vehicle_hazard", "light_hazard"]), m(&["vehicle_hazard", "junction"]), m(&[])];
        assert_eq!(sits[1].hazard, Some("light_hazard"));
        assert_eq!(vehicle_stop_frames(&sits, &wps, 0.4).unwrap(), vec![0]);
        assert!(vehicle_stop_frames(&sits[..3], &wps, 0.4).is_err());
        assert_eq!(label_speeds(&wps).unwrap(), vec![0.0, 0.0, 2.0, 0.0]);
        // Only frame 1 names a red light (first, ahead of its vehicle).
        assert_eq!(red_light_frames(&sits), vec![1]);
        assert_eq!(red_light_frames(&[m(&["light_hazard", "junction"]), m(&["junction"])]), vec![0]);
    }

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

    #[test]
    fn speed_noise_is_gaussian_and_clamped_at_zero() {
        tch::manual_seed(3);
        let n = 40_000;
        let fast = noisy_speed(&Tensor::full([n, 1], 5.0, (Kind::Float, Device::Cpu)), 1.0);
        let (mean, std) = (f64::try_from(fast.mean(Kind::Float)).unwrap(), f64::try_from(fast.std(true)).unwrap());
        assert!((mean - 5.0).abs() < 0.03 && (std - 1.0).abs() < 0.03, "mean {mean}, std {std}");
        // From standstill, half the draws are negative and clamp to exactly 0; the rest follow |N(0, 1)|.
        let still = noisy_speed(&Tensor::zeros([n, 1], (Kind::Float, Device::Cpu)), 1.0);
        let zeros = f64::try_from(still.eq(0.0).to_kind(Kind::Float).mean(Kind::Float)).unwrap();
        assert!((zeros - 0.5).abs() < 0.02, "{zeros}");
        assert!(f64::try_from(still.min()).unwrap() >= 0.0);
        // E[max(0, N(0,1))] = 1/√(2π) ≈ 0.3989.
        let m = f64::try_from(still.mean(Kind::Float)).unwrap();
        assert!((m - 0.3989).abs() < 0.01, "{m}");
        // Off: the input passes through unchanged.
        let s = Tensor::from_slice(&[0.0f32, 3.0, 8.0]);
        assert!(noisy_speed(&s, 0.0).equal(&s));
    }
}
