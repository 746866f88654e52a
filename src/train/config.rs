//! The trainer's settings (the `endfuser train` flags, saved as `train_config.yaml` with every run) and the
//! state saved with every checkpoint.
use std::path::PathBuf;

/// Everything a training run depends on. The command line is this struct (`endfuser train --help`); its
/// defaults are [`TrainConfig::default`]'s.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize, clap::Args)]
pub struct TrainConfig {
    /// Dataset roots (searched for TF++ route folders).
    #[arg(long, required = true, num_args = 1..)]
    pub data: Vec<PathBuf>,
    /// Validation roots (default: every 10th route of --data is held out).
    #[arg(long, num_args = 1..)]
    pub val_data: Vec<PathBuf>,
    /// Without `val_data`, every this-many-th route of `data` is held out for validation.
    #[arg(skip = defaults().val_every_nth_route)]
    pub val_every_nth_route: usize,
    #[arg(long, default_value_os_t = defaults().out)]
    pub out: PathBuf,
    #[arg(long, default_value_t = defaults().preset)]
    pub preset: String,
    /// Feed the planner TF++'s driving command (the data's `command`) next to the speed, on top of the preset
    /// (`denoiser.use_discrete_command`).
    #[serde(default)]
    #[arg(long)]
    pub discrete_command: bool,
    #[arg(long, default_value_t = defaults().epochs)]
    pub epochs: usize,
    #[arg(long, default_value_t = defaults().batch_size)]
    pub batch_size: i64,
    /// Noisy copies of each label per backbone pass.
    #[arg(long, default_value_t = defaults().noises_per_frame)]
    pub noises_per_frame: i64,
    #[arg(long, default_value_t = defaults().lr)]
    pub lr: f64,
    #[arg(long, default_value_t = defaults().weight_decay)]
    pub weight_decay: f64,
    #[arg(long, default_value_t = defaults().seed)]
    pub seed: u64,
    /// Colour augmentation: per-sample brightness and contrast jitter (± this fraction) and per-channel gain
    /// (0 = off).
    #[arg(long, default_value_t = defaults().color_jitter)]
    pub color_jitter: f64,
    /// TF++ camera-shift augmentation (`augment_percentage`): the chance that a training frame is replaced by its
    /// `rgb_augmented/` twin, labels and LiDAR moved into the shifted frame. 0 turns it off (and then data without
    /// `rgb_augmented/`, collected with --no-shift-camera, can be used).
    #[arg(long, default_value_t = defaults().shift_augment)]
    pub shift_augment: f64,
    /// Std (m/s) of Gaussian noise added to the ego-speed input of every training frame (clamped at 0; the labels
    /// stay). Against copycat: the expert's next speed is its current one, so a net that trusts the speed input keeps
    /// standing once stopped and, above the expert's 8 m/s, extrapolates into a speed runaway. With noise the input
    /// only hints at the speed and the image has to decide. 0 turns it off.
    #[arg(long, default_value_t = defaults().speed_noise)]
    pub speed_noise: f64,
    /// Initialise `backbone.*` from a TF++ checkpoint (safetensors, TF++ names).
    #[arg(long)]
    pub init_backbone: Option<PathBuf>,
    /// Stop (after a checkpoint) once this much wall time has passed; the run can be resumed.
    #[arg(long)]
    pub max_minutes: Option<f64>,
    /// Stop after this many optimiser steps (mid-epoch; no validation; final.safetensors is still written), for
    /// smoke runs and for checking that a retraining follows a logged run step for step.
    #[serde(default)]
    #[arg(long)]
    pub max_steps: Option<u64>,
    /// Frames used for validation each epoch (the first ones of the validation set).
    #[arg(long, default_value_t = defaults().val_frames)]
    pub val_frames: i64,
    #[arg(skip = defaults().val_candidates)]
    pub val_candidates: i64,
    #[arg(skip = defaults().val_steps)]
    pub val_steps: i64,
    /// Also train on routes whose expert score is below 100 (TF++ does not).
    #[arg(long)]
    pub all_routes: bool,
    #[arg(skip = defaults().jobs)]
    pub jobs: usize,
    /// Keep an exponential moving average of the weights with this decay per step (e.g. 0.999; 0 = off). The EMA
    /// weights are validated (the raw ones too, as `val_raw`) and become `final.safetensors`; the raw ones are
    /// `final_raw.safetensors`. The raw run is the same as without EMA, step for step.
    #[serde(default)]
    #[arg(long, default_value_t = defaults().ema_decay)]
    pub ema_decay: f64,
    /// Weight of TF++'s auxiliary BEV semantic loss (cross-entropy over the 11 classes on the camera-visible BEV
    /// pixels, `bev_semantics/` labels) added to the x0 loss; 0 = off. Needs a model with the head (`--preset
    /// lite_bev`) and data with the labels.
    #[serde(default)]
    #[arg(long, default_value_t = defaults().bev_semantic_weight)]
    pub bev_semantic_weight: f64,
    /// Instead of a fixed --bev-semantic-weight: weight the BEV semantic loss every step so that, weighted, it stays
    /// at this fraction of the x0 loss (0.5 = half; moving averages of both losses, [`super::balance::LossBalance`]);
    /// 0 = off.
    #[serde(default)]
    #[arg(long, default_value_t = defaults().bev_semantic_balance)]
    pub bev_semantic_balance: f64,
    /// Extra copies per epoch of every pull-away frame (the car stands and the expert drives off), against the
    /// missed restarts of a model that learned to stop; 0 = off.
    #[serde(default)]
    #[arg(long, default_value_t = defaults().oversample_pull_away)]
    pub oversample_pull_away: usize,
    /// Extra copies per epoch of every turning frame (the target point --turn-min-deg or more off the heading),
    /// against the closed loop's missed turns; 0 = off.
    #[serde(default)]
    #[arg(long, default_value_t = defaults().oversample_turns)]
    pub oversample_turns: usize,
    /// The target bearing (°, to either side) from which a frame counts as turning.
    #[serde(default = "default_turn_min_deg")]
    #[arg(long, default_value_t = defaults().turn_min_deg)]
    pub turn_min_deg: f64,
    /// Extra copies per epoch of the left-turning frames only, on top of --oversample-turns (the data has about
    /// half as many left-turn frames as right-turn ones); 0 = off.
    #[serde(default)]
    #[arg(long, default_value_t = defaults().oversample_left_turns)]
    pub oversample_left_turns: usize,
    /// Extra copies per epoch of every frame where the expert stops for the vehicle ahead, against the closed
    /// loop's creeping into a slow or standing leader; 0 = off.
    #[serde(default)]
    #[arg(long, default_value_t = defaults().oversample_vehicle_stops)]
    pub oversample_vehicle_stops: usize,
    /// Train on every Nth sample of each training route (validation keeps all): the cache holds every training
    /// frame (and its camera-shift twin) in memory. 0 is refused.
    #[serde(default = "one")]
    #[arg(long, default_value_t = defaults().frame_stride, value_parser = parse_stride)]
    pub frame_stride: usize,
    /// Leave out every frame whose first hazard is a red light within 10 m: with the lamps hidden from the sensors
    /// (sim --hide-light-heads) those stops have no visible cause. Leaving them out did not mend the closed loop's
    /// creeping under such lights (docs/experiments.md), so it is off by default.
    #[serde(default)]
    #[arg(long)]
    pub drop_red_light_frames: bool,
    /// TF++'s MultiStepLR: the learning rate is multiplied by --lr-gamma at the start of each of these epochs
    /// (counted from 0, as PyTorch's scheduler counts them).
    #[serde(default = "tfpp_lr_milestones")]
    #[arg(long, value_delimiter = ',', default_values_t = defaults().lr_milestones)]
    pub lr_milestones: Vec<usize>,
    #[serde(default = "tfpp_lr_gamma")]
    #[arg(long, default_value_t = defaults().lr_gamma)]
    pub lr_gamma: f64,
    /// With per-waypoint ranges (`diffusion.waypoint_ranges`), weigh each coordinate's squared x0 error by
    /// (its half-range / the global half-range)², so that the loss weighs metres as `lite`'s does. Without it the
    /// near waypoints, whose ranges are narrowest, dominate the loss. No effect without per-waypoint ranges.
    #[serde(default)]
    #[arg(long)]
    pub metric_loss: bool,
    /// The trainer that wrote the shipped weights: libtorch's `nn::AdamW` (its moments cannot be saved, so
    /// --resume restarts them from zero) and the generators seeded once per run instead of once per epoch.
    /// `launch_scripts/train_lite.sh` uses it to rewrite `weights/lite.safetensors` bit for bit.
    #[serde(default)]
    #[arg(long)]
    pub libtorch_adamw: bool,
}

fn defaults() -> TrainConfig {
    TrainConfig::default()
}

/// A frame stride of at least 1.
fn parse_stride(s: &str) -> Result<usize, String> {
    match s.parse::<usize>() {
        Ok(0) => Err("0 would train on nothing; 1 keeps every frame".into()),
        Ok(n) => Ok(n),
        Err(e) => Err(e.to_string()),
    }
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
            discrete_command: false,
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
            bev_semantic_balance: 0.0,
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
    /// The moving averages of `--bev-semantic-balance` (x0, BEV) after the last step.
    #[serde(default)]
    pub bev_balance_ema: Option<[f64; 2]>,
}

fn default_turn_min_deg() -> f64 {
    30.0
}


#[cfg(test)]
mod tests {
    use super::*;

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
}
