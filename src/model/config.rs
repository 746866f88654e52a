//! Model configuration: a small serde struct with named presets (`tfpp`, `lite`).
//!
//! Every size that shapes a weight tensor lives here, so a YAML sidecar next to a safetensors file fully describes
//! the network that file belongs to.
use serde::{Deserialize, Serialize};

/// A RegNet encoder (timm `regnet` layout: stem + 4 stages of SE bottleneck blocks).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RegNetConfig {
    pub stem_width: i64,
    pub widths: [i64; 4],
    pub depths: [i64; 4],
    pub group_width: i64,
    /// SE reduction width = round(se_ratio · block input channels).
    pub se_ratio: f64,
}

impl RegNetConfig {
    /// timm `regnety_032` (RegNetY-3.2GF), as used twice by TF++.
    pub fn regnety_032() -> Self {
        Self { stem_width: 32, widths: [72, 216, 576, 1512], depths: [2, 5, 13, 1], group_width: 24, se_ratio: 0.25 }
    }
}

/// The TransFuser++ backbone: image and LiDAR encoders fused by a GPT after each stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BackboneConfig {
    pub image_encoder: RegNetConfig,
    pub lidar_encoder: RegNetConfig,
    /// Model input image size [H, W]; the preprocessor resizes the camera image to this.
    pub image_size: [i64; 2],
    /// LiDAR BEV input size [H, W]. 256 × 256 is the TF++ histogram (±32 m at 4 px/m).
    pub lidar_size: [i64; 2],
    /// Image tokens per fusion block [rows, cols] (TF++: image size / 32).
    pub img_anchors: [i64; 2],
    /// LiDAR tokens per fusion block [rows, cols] (TF++: 8 × 8).
    pub lidar_anchors: [i64; 2],
    pub fusion_layers: i64,
    pub fusion_heads: i64,
    /// MLP expansion inside the fusion GPT.
    pub fusion_block_exp: i64,
    /// ImageNet normalisation inside the model (TF++ `normalize_imagenet`); the input is RGB 0..255.
    pub normalize_imagenet: bool,
    /// Build the BEV FPN (`c5_conv`, `up_conv5`, `up_conv4`). Planning never uses it: it feeds the auxiliary BEV
    /// semantic head in training, and lets a TF++ checkpoint's backbone load strictly.
    pub bev_fpn: bool,
    /// Channels of the BEV FPN (TF++ `bev_features_chanels`: 64).
    #[serde(default = "default_bev_channels")]
    pub bev_channels: i64,
}

fn default_bev_channels() -> i64 {
    64
}

/// Auxiliary perception heads, trained alongside the planner and never evaluated at inference (the paper's
/// Fig. 2a: TF++ learns BEV segmentation, BEV detection, depth and perspective segmentation next to planning).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AuxConfig {
    /// TF++'s BEV semantic head (`bev_semantic_decoder`, 11 classes, on the BEV FPN features).
    pub bev_semantic: bool,
}

/// The diffusion-transformer denoiser (after Chi et al.'s `TransformerForDiffusion`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DenoiserConfig {
    /// Token width; also the memory width produced by `change_channel`.
    pub d_model: i64,
    pub n_layers: i64,
    pub n_heads: i64,
    /// Feed-forward width = ff_mult · d_model.
    pub ff_mult: i64,
    pub n_waypoints: i64,
    /// Target point enters the embedding as metres · tp_scale (a fixed scale, not learned statistics).
    pub tp_scale: f64,
    /// Ego speed enters the embedding as (m/s) · speed_scale.
    pub speed_scale: f64,
    /// TF++'s `use_discrete_command`: the speed token's input is [speed · speed_scale, the 6-way one-hot of the
    /// driving command] (TF++'s extra-sensor token), so the planner knows which way to take at a junction where the
    /// target point alone leaves it open until late. Off: speed only.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub use_discrete_command: bool,
}

/// Diffusion process and sampler defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DiffusionConfig {
    /// DDPM training steps K (squared-cosine schedule).
    pub train_steps: i64,
    /// Default DDIM steps S at inference.
    pub ddim_steps: i64,
    /// DDIM η: 0 is deterministic given the initial noise.
    pub eta: f64,
    /// Default number of candidates N.
    pub num_candidates: i64,
    /// Clip the predicted clean trajectory to the normalised range [-1, 1].
    pub clip_sample: bool,
    /// Metric range of waypoint x (forward, m) mapped linearly to [-1, 1]. CARLA ego frame.
    pub x_range: [f64; 2],
    /// Metric range of waypoint y (right, m) mapped linearly to [-1, 1]. CARLA ego frame.
    pub y_range: [f64; 2],
    /// Per-waypoint ranges `[x_min, x_max, y_min, y_max]` (m, CARLA ego frame), one per waypoint; when given they
    /// replace `x_range` / `y_range` (Diffusion Policy's per-dimension min-max normaliser). Why: under one global
    /// range the near waypoints, which span a few metres, fill a sliver of [-1, 1], and at the 2-step sampler's
    /// second step (ᾱ ≈ 0.5) the noise drowns the difference between their modes (stop or go), so even an exact
    /// x0-predictor returns blends of the modes instead of the modes.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub waypoint_ranges: Vec<[f64; 4]>,
}

/// Runtime switches that do not change any weight.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RuntimeConfig {
    /// Run the network in fp16 on CUDA (ignored on CPU).
    pub half_on_cuda: bool,
    /// cudnn benchmark mode on CUDA.
    pub cudnn_benchmark: bool,
    /// Run the network in bfloat16 on CPU (fast where oneDNN has AMX / AVX-512-BF16; slower elsewhere).
    pub bf16_on_cpu: bool,
    /// On CPU, run the backbone's image and LiDAR branches, and two halves of the candidates, side by side on two
    /// threads (the caller's and a helper with as many intra-op threads). The same bits as one thread
    /// (`model::parallel`'s test).
    pub parallel_on_cpu: bool,
}

impl Default for RuntimeConfig {
    fn default() -> Self {
        Self { half_on_cuda: false, cudnn_benchmark: false, bf16_on_cpu: false, parallel_on_cpu: false }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Preset name this config came from (informational).
    pub name: String,
    pub backbone: BackboneConfig,
    pub denoiser: DenoiserConfig,
    pub diffusion: DiffusionConfig,
    #[serde(default)]
    pub aux: AuxConfig,
    #[serde(default)]
    pub runtime: RuntimeConfig,
}

impl Config {
    /// The paper's model: TF++ backbone exactly (`tfpp.md` §4), 8-layer 4-head 256-wide denoiser.
    pub fn tfpp() -> Self {
        Self {
            name: "tfpp".into(),
            backbone: BackboneConfig {
                image_encoder: RegNetConfig::regnety_032(),
                lidar_encoder: RegNetConfig::regnety_032(),
                image_size: [256, 1024],
                lidar_size: [256, 256],
                img_anchors: [8, 32],
                lidar_anchors: [8, 8],
                fusion_layers: 2,
                fusion_heads: 4,
                fusion_block_exp: 4,
                normalize_imagenet: true,
                bev_fpn: true,
                bev_channels: 64,
            },
            denoiser: DenoiserConfig {
                d_model: 256,
                n_layers: 8,
                n_heads: 4,
                ff_mult: 4,
                n_waypoints: crate::planning::HORIZON as i64,
                tp_scale: 1.0 / 32.0,
                speed_scale: 1.0 / 10.0,
                // The paper's backbone is TF++ with the discrete command.
                use_discrete_command: true,
            },
            diffusion: DiffusionConfig::default_paper(),
            aux: AuxConfig { bev_semantic: true },
            runtime: RuntimeConfig::default(),
        }
    }

    /// Same structure, sized for a 2-core CPU: ≥ 10 Hz at N=128 and about an hour of training.
    ///
    /// - image input 3 × 128 × 512 (the 1024 × 256 camera downsampled 2×), LiDAR BEV unchanged at 256 × 256;
    /// - RegNet widths [24, 48, 96, 192], depths [1, 1, 2, 1], stem 16, group width 8;
    /// - fusion tokens 4 × 16 image + 8 × 8 LiDAR = 128;
    /// - denoiser 96 wide, 2 layers, 4 heads, FF 2×: the decoder runs N·8 = 1024 tokens per DDIM step, and at this
    ///   size a frame (S=2, N=128) fits a 20 Hz budget on one core.
    ///
    /// No auxiliary head: see `lite_bev`.
    pub fn lite() -> Self {
        let enc = RegNetConfig { stem_width: 16, widths: [24, 48, 96, 192], depths: [1, 1, 2, 1], group_width: 8, se_ratio: 0.25 };
        Self {
            name: "lite".into(),
            backbone: BackboneConfig {
                image_encoder: enc.clone(),
                lidar_encoder: enc,
                image_size: [128, 512],
                lidar_size: [256, 256],
                img_anchors: [4, 16],
                lidar_anchors: [8, 8],
                fusion_layers: 1,
                fusion_heads: 4,
                fusion_block_exp: 4,
                normalize_imagenet: true,
                bev_fpn: false,
                bev_channels: 64,
            },
            denoiser: DenoiserConfig {
                d_model: 96,
                n_layers: 2,
                n_heads: 4,
                ff_mult: 2,
                n_waypoints: crate::planning::HORIZON as i64,
                tp_scale: 1.0 / 32.0,
                speed_scale: 1.0 / 10.0,
                use_discrete_command: false,
            },
            diffusion: DiffusionConfig::default_paper(),
            aux: AuxConfig::default(),
            runtime: RuntimeConfig::default(),
        }
    }

    /// `lite` with TF++'s auxiliary BEV semantic head (training only; the planning path is `lite`'s) on a
    /// 32-channel BEV FPN (TF++: 64): at 64 × 64 cells its 3 × 3 convolutions are the costliest layers of a training
    /// step, and 32 channels keep the step 24 % slower than `lite`'s instead of about twice.
    pub fn lite_bev() -> Self {
        let mut c = Self::lite();
        c.name = "lite_bev".into();
        c.backbone.bev_fpn = true;
        c.backbone.bev_channels = 32;
        c.aux.bev_semantic = true;
        c
    }

    /// `lite` with per-waypoint trajectory ranges ([`DiffusionConfig::per_waypoint_ranges`]) instead of one range
    /// for all eight waypoints.
    pub fn lite_wpnorm() -> Self {
        let mut c = Self::lite();
        c.name = "lite_wpnorm".into();
        c.diffusion.waypoint_ranges = DiffusionConfig::per_waypoint_ranges();
        c
    }

    pub fn preset(name: &str) -> Option<Self> {
        match name {
            "tfpp" => Some(Self::tfpp()),
            "lite" => Some(Self::lite()),
            "lite_bev" => Some(Self::lite_bev()),
            "lite_wpnorm" => Some(Self::lite_wpnorm()),
            _ => None,
        }
    }

    pub const PRESETS: [&'static str; 4] = ["tfpp", "lite", "lite_bev", "lite_wpnorm"];

    /// Structural checks that would otherwise surface as an obscure libtorch shape error.
    pub fn validate(&self) -> Result<(), String> {
        let b = &self.backbone;
        for (name, enc) in [("image_encoder", &b.image_encoder), ("lidar_encoder", &b.lidar_encoder)] {
            for (i, w) in enc.widths.iter().enumerate() {
                if w % enc.group_width != 0 {
                    return Err(format!("backbone.{name}.widths[{i}]={w} is not a multiple of group_width {}", enc.group_width));
                }
            }
        }
        for (i, w) in b.image_encoder.widths.iter().enumerate() {
            if w % b.fusion_heads != 0 {
                return Err(format!("backbone.image_encoder.widths[{i}]={w} is not divisible by fusion_heads {}", b.fusion_heads));
            }
        }
        if self.aux.bev_semantic && !b.bev_fpn {
            return Err("aux.bev_semantic needs backbone.bev_fpn (the head reads the BEV FPN features)".into());
        }
        if b.bev_fpn && b.bev_channels < 1 {
            return Err(format!("backbone.bev_channels={} must be ≥ 1", b.bev_channels));
        }
        let d = &self.denoiser;
        if d.n_waypoints != crate::planning::HORIZON as i64 {
            return Err(format!("denoiser.n_waypoints={} but the planner and messages use {} waypoints", d.n_waypoints, crate::planning::HORIZON));
        }
        if d.d_model % d.n_heads != 0 || d.d_model % 4 != 0 {
            return Err(format!("denoiser.d_model={} must be divisible by n_heads={} and by 4", d.d_model, d.n_heads));
        }
        let df = &self.diffusion;
        if !(1..=df.train_steps).contains(&df.ddim_steps) {
            return Err(format!("diffusion.ddim_steps={} must be in 1..={}", df.ddim_steps, df.train_steps));
        }
        if df.num_candidates < 1 {
            return Err("diffusion.num_candidates must be ≥ 1".into());
        }
        if !(df.eta >= 0.0) {
            return Err(format!("diffusion.eta={} must be ≥ 0", df.eta));
        }
        if df.x_range[1] <= df.x_range[0] || df.y_range[1] <= df.y_range[0] {
            return Err("diffusion.x_range / y_range must be [min, max] with min < max".into());
        }
        if !df.waypoint_ranges.is_empty() && df.waypoint_ranges.len() != d.n_waypoints as usize {
            return Err(format!("diffusion.waypoint_ranges has {} rows but there are {} waypoints", df.waypoint_ranges.len(), d.n_waypoints));
        }
        if let Some(i) = df.waypoint_ranges.iter().position(|r| !(r[1] > r[0] && r[3] > r[2])) {
            return Err(format!("diffusion.waypoint_ranges[{i}] must be [x_min, x_max, y_min, y_max] with min < max"));
        }
        Ok(())
    }
}

impl DiffusionConfig {
    /// Ranges for waypoint k = 0..7 (0.25 s apart) that fit the expert's labels with their camera-shift twins:
    /// x ∈ [−1, 2(k+1) + 1] m (the expert never exceeds 8 m/s) and |y| ≤ 1.5 + 8.5 k/7 m (the widest turn's lateral
    /// offset, 7.5 m at 2 s, plus the twins' 1 m shift and 5° turn).
    pub fn per_waypoint_ranges() -> Vec<[f64; 4]> {
        (0..crate::planning::HORIZON).map(|k| {
            let y = 1.5 + 8.5 * k as f64 / 7.0;
            [-1.0, 2.0 * (k + 1) as f64 + 1.0, -y, y]
        }).collect()
    }

    /// K=100 squared-cosine DDPM, 2 DDIM steps, η=0, N=128.
    ///
    /// Trajectory normalisation: x ∈ [−4, 28] m and y ∈ [−16, 16] m (CARLA ego frame) map linearly to [−1, 1].
    /// 28 m covers 2 s at 14 m/s, beyond any speed in the TF++ data (expert target ≤ 8 m/s).
    pub fn default_paper() -> Self {
        Self {
            train_steps: 100,
            ddim_steps: 2,
            eta: 0.0,
            num_candidates: 128,
            clip_sample: true,
            x_range: [-4.0, 28.0],
            y_range: [-16.0, 16.0],
            waypoint_ranges: vec![],
        }
    }
}
