//! EnDfuser in tch: TF++ backbone → BEV memory + conditioning → DDIM-sampled diffusion transformer.
//!
//! Everything here works in the model's frame, the CARLA ego frame (x forward, y right, metres). Conversion from
//! and to REP-103 happens in [`crate::frames`], never in here.
pub mod backbone;
pub mod config;
pub mod denoiser;
pub mod diffusion;
pub mod fusion;
pub mod layers;
pub mod parallel;
pub mod regnet;
pub mod weights;

pub use config::Config;
pub use diffusion::{DdimSampler, NoiseSchedule};
pub use weights::WeightsError;

use backbone::{BackboneOutput, TransfuserBackbone};
use denoiser::{Conditioning, Denoiser};
pub use denoiser::FrameMemory;
use std::path::{Path, PathBuf};
use tch::{nn, nn::Module, Device, Kind, Tensor};

/// DETR / TF++ `PositionEmbeddingSine` (normalize=True, scale 2π, temperature 10⁴) for an H × W grid:
/// (1, 2·npf, H, W), channels [0, npf) encode the row, [npf, 2·npf) the column, sin/cos interleaved.
pub fn sine_position_encoding(h: i64, w: i64, num_pos_feats: i64) -> Tensor {
    let eps = 1e-6;
    let scale = 2.0 * std::f64::consts::PI;
    let npf = num_pos_feats as usize;
    let dim_t: Vec<f64> = (0..npf).map(|j| 10000f64.powf(2.0 * (j / 2) as f64 / npf as f64)).collect();
    let (hu, wu) = (h as usize, w as usize);
    let mut out = vec![0f32; 2 * npf * hu * wu];
    for i in 0..hu {
        for j in 0..wu {
            let y = (i + 1) as f64 / (h as f64 + eps) * scale;
            let x = (j + 1) as f64 / (w as f64 + eps) * scale;
            for c in 0..npf {
                let f = |v: f64| if c % 2 == 0 { (v / dim_t[c]).sin() } else { (v / dim_t[c]).cos() };
                out[(c * hu + i) * wu + j] = f(y) as f32;
                out[((npf + c) * hu + i) * wu + j] = f(x) as f32;
            }
        }
    }
    Tensor::from_slice(&out).view([1, 2 * num_pos_feats, h, w])
}

/// (B, 6) one-hot of CARLA road-option codes, as TF++'s `command_to_one_hot` codes them.
pub fn command_one_hot(codes: &[i64], device: Device) -> Tensor {
    let v: Vec<f32> = codes.iter().flat_map(|&c| crate::planning::RoadOption::one_hot(c)).collect();
    Tensor::from_slice(&v).view([codes.len() as i64, denoiser::COMMANDS]).to_device(device)
}

/// Everything computed once per frame.
pub struct FrameEncoding {
    pub backbone: BackboneOutput,
    pub memory: FrameMemory,
}

/// TF++'s `bev_semantic_decoder` (`tfpp.md` §9): conv 3 × 3 + ReLU, conv 1 × 1 to the 11 BEV classes, on the BEV
/// FPN features; the logits are upsampled bilinearly to the 256 × 256 label grid. Training only.
#[derive(Debug)]
pub struct BevSemanticHead {
    conv: nn::Conv2D,
    classify: nn::Conv2D,
    out_size: [i64; 2],
}

impl BevSemanticHead {
    pub const CLASSES: i64 = 11;

    pub fn new(p: nn::Path, channels: i64, out_size: [i64; 2]) -> Self {
        // Sequential indices as in TF++: 0 conv, 1 ReLU, 2 conv.
        Self { conv: layers::conv3x3(&p / 0, channels, channels), classify: layers::conv1x1(&p / 2, channels, Self::CLASSES), out_size }
    }

    /// (B, C, 64, 64) BEV features → (B, 11, 256, 256) logits.
    pub fn forward(&self, bev_features: &Tensor) -> Tensor {
        let x = self.classify.forward(&self.conv.forward(bev_features).relu());
        layers::resize_bilinear(&x, self.out_size[0], self.out_size[1])
    }
}

/// The network. Parameter paths: `backbone.*` (TF++ names), `change_channel.*` (TF++ name), `cond.*`, `denoiser.*`,
/// and the training-only `bev_semantic_decoder.*` (TF++ name).
#[derive(Debug)]
pub struct EnDfuser {
    pub backbone: TransfuserBackbone,
    bev_semantic: Option<BevSemanticHead>,
    change_channel: nn::Conv2D,
    bev_pos: Tensor,
    pub cond: Conditioning,
    pub denoiser: Denoiser,
    pub schedule: NoiseSchedule,
    cfg: Config,
}

impl EnDfuser {
    pub fn new(p: &nn::Path, cfg: &Config) -> Self {
        let d = cfg.denoiser.d_model;
        let [h, w] = cfg.backbone.lidar_anchors;
        Self {
            backbone: TransfuserBackbone::new(p / "backbone", &cfg.backbone),
            bev_semantic: cfg.aux.bev_semantic.then(|| BevSemanticHead::new(p / "bev_semantic_decoder", cfg.backbone.bev_channels, cfg.backbone.lidar_size)),
            change_channel: layers::conv1x1(p / "change_channel", cfg.backbone.lidar_encoder.widths[3], d),
            bev_pos: sine_position_encoding(h, w, d / 2).to_device(p.device()),
            cond: Conditioning::new(p / "cond", &cfg.denoiser),
            denoiser: Denoiser::new(p / "denoiser", &cfg.denoiser),
            schedule: NoiseSchedule::squared_cosine(cfg.diffusion.train_steps as usize),
            cfg: cfg.clone(),
        }
    }

    pub fn config(&self) -> &Config {
        &self.cfg
    }

    /// Whether the planner reads the driving command ([`config::DenoiserConfig::use_discrete_command`]).
    pub fn uses_command(&self) -> bool {
        self.cfg.denoiser.use_discrete_command
    }

    /// Change runtime switches (they shape no weight).
    pub fn set_runtime(&mut self, f: impl FnOnce(&mut config::RuntimeConfig)) {
        f(&mut self.cfg.runtime);
    }

    /// BEV memory tokens from the final LiDAR-branch features: 1×1 conv to d, + sine position, flattened
    /// row-major (token = row·W + col), then the TP and speed (+ command) tokens. (B, 64 + 2, d).
    pub fn memory_tokens(&self, lidar_features: &Tensor, target_point: &Tensor, speed: &Tensor, command: &Tensor) -> Tensor {
        let kind = self.backbone.dtype();
        let bev = self.change_channel.forward(lidar_features) + self.bev_pos.to_kind(kind);
        let bev = bev.flatten(2, 3).transpose(1, 2);
        let cond = self.cond.frame_tokens(&target_point.to_kind(kind), &speed.to_kind(kind), command);
        Tensor::cat(&[bev, cond], 1)
    }

    /// image (B, 3, H, W) RGB 0..255, lidar (B, 1, 256, 256), target_point (B, 2) m CARLA ego, speed (B, 1) m/s,
    /// command (B, 6) one-hot of TF++'s driving command ([`command_one_hot`]).
    pub fn encode(&self, image: &Tensor, lidar: &Tensor, target_point: &Tensor, speed: &Tensor, command: &Tensor) -> FrameEncoding {
        let backbone = self.backbone.forward_with(image, lidar, self.parallel(image.device()));
        let tokens = self.memory_tokens(&backbone.lidar_features, target_point, speed, command);
        FrameEncoding { memory: self.denoiser.frame_memory(tokens), backbone }
    }

    /// BEV semantic logits (B, 11, 256, 256) from the final LiDAR-branch features, when the model has the head.
    pub fn bev_semantic_logits(&self, lidar_features: &Tensor) -> Option<Tensor> {
        let head = self.bev_semantic.as_ref()?;
        Some(head.forward(&self.backbone.bev_features(lidar_features)?).to_kind(Kind::Float))
    }

    /// τ̂⁰ for normalised noisy trajectories x_t (Bm·N, 8, 2) at steps k (Bm,), one k per frame.
    pub fn predict_x0(&self, memory: &FrameMemory, x_t: &Tensor, k: &Tensor) -> Tensor {
        self.denoiser.forward(memory, x_t, &self.cond.step_token(k)).to_kind(Kind::Float)
    }

    /// Draw N candidates per frame with DDIM. `noise` (Bm·N, 8, 2) overrides the N(0, I) start.
    /// Returns metres in the CARLA ego frame, (Bm·N, 8, 2) fp32.
    pub fn sample(&self, memory: &FrameMemory, n: i64, sampler: &DdimSampler, noise: Option<&Tensor>) -> Tensor {
        let bm = memory.batch();
        let dev = memory.tokens.device();
        let w = self.cfg.denoiser.n_waypoints;
        let x_t = match noise {
            Some(z) => z.to_device(dev).to_kind(Kind::Float),
            None => Tensor::randn([bm * n, w, 2], (Kind::Float, dev)),
        };
        if self.parallel(dev) && bm == 1 && n >= 2 {
            // Candidates are independent through every step: half of them on the helper thread.
            let parts = x_t.split_with_sizes([n / 2, n - n / 2], 0);
            let (a, b) = parallel::join(&(self, memory, sampler, &parts[0]), |(m, mem, s, x)| m.sample_from(mem, x.shallow_clone(), s), || self.sample_from(memory, parts[1].shallow_clone(), sampler));
            return Tensor::cat(&[a, b], 0);
        }
        self.sample_from(memory, x_t, sampler)
    }

    /// DDIM from x_t (Bm·N, 8, 2) to metres.
    fn sample_from(&self, memory: &FrameMemory, x_t: Tensor, sampler: &DdimSampler) -> Tensor {
        let (bm, dev) = (memory.batch(), memory.tokens.device());
        let x0 = sampler.sample(x_t, |x, k| self.predict_x0(memory, x, &Tensor::full([bm], k, (Kind::Int64, dev))));
        self.denormalize(&x0)
    }

    /// Whether to split a frame's work over two threads ([`config::RuntimeConfig::parallel_on_cpu`]).
    fn parallel(&self, dev: Device) -> bool {
        self.cfg.runtime.parallel_on_cpu && dev == Device::Cpu
    }

    /// Centre and half-width of the normalisation: (2,) for the global range, (n_waypoints, 2) per waypoint.
    fn range_tensors(&self, dev: Device) -> (Tensor, Tensor) {
        let d = &self.cfg.diffusion;
        let global = [[d.x_range[0], d.x_range[1], d.y_range[0], d.y_range[1]]];
        let rows: &[[f64; 4]] = if d.waypoint_ranges.is_empty() { &global } else { &d.waypoint_ranges };
        let center: Vec<f32> = rows.iter().flat_map(|r| [((r[0] + r[1]) / 2.0) as f32, ((r[2] + r[3]) / 2.0) as f32]).collect();
        let half: Vec<f32> = rows.iter().flat_map(|r| [((r[1] - r[0]) / 2.0) as f32, ((r[3] - r[2]) / 2.0) as f32]).collect();
        let shape: &[i64] = if d.waypoint_ranges.is_empty() { &[2] } else { &[rows.len() as i64, 2] };
        (Tensor::from_slice(&center).view(shape).to_device(dev), Tensor::from_slice(&half).view(shape).to_device(dev))
    }

    /// Metres (…, 8, 2) → the normalised range [−1, 1] of `diffusion.x_range` / `y_range` (or `waypoint_ranges`).
    pub fn normalize(&self, traj_m: &Tensor) -> Tensor {
        let (c, h) = self.range_tensors(traj_m.device());
        (traj_m - c) / h
    }

    pub fn denormalize(&self, traj_n: &Tensor) -> Tensor {
        let (c, h) = self.range_tensors(traj_n.device());
        traj_n * h + c
    }

    /// Eq. (3): ‖τ⁰ − τ_θ(√ᾱ_k τ⁰ + √(1−ᾱ_k) ε, O, k)‖², in normalised units, averaged: the objective
    /// endfuser_torch trains, for its parity test. `traj_m` (B, 8, 2; metres), one step `k` (B) per frame and
    /// m = eps.rows / B noises `eps` (B·m, 8, 2) per frame, row `i·m + j` being frame `i`'s `j`-th.
    pub fn diffusion_loss(&self, memory: &FrameMemory, traj_m: &Tensor, k: &Tensor, eps: &Tensor) -> Tensor {
        let m = eps.size()[0] / traj_m.size()[0];
        let x0 = self.normalize(traj_m).repeat_interleave_self_int(m, Some(0), None);
        let x_t = self.schedule.add_noise(&x0, eps, &k.repeat_interleave_self_int(m, Some(0), None));
        (self.predict_x0(memory, &x_t, k) - x0).square().mean(Kind::Float)
    }
}

/// The network together with the variable store that owns its weights.
#[derive(Debug)]
pub struct Model {
    pub vs: nn::VarStore,
    pub net: EnDfuser,
    pub device: Device,
}

impl Model {
    /// Freshly initialised weights (seeded). Untrained: for benchmarks, tests and as a training start only.
    pub fn new_init(cfg: &Config, device: Device, seed: i64) -> Result<Self, WeightsError> {
        cfg.validate().map_err(|msg| WeightsError::Config { path: "<preset>".into(), msg })?;
        tch::manual_seed(seed);
        let vs = nn::VarStore::new(device);
        let net = EnDfuser::new(&vs.root(), cfg);
        Ok(Self { vs, net, device })
    }

    /// Load `weights` (safetensors) with its YAML sidecar config.
    pub fn load(weights: &Path, device: Device) -> Result<Self, WeightsError> {
        let cfg = load_config(&weights::sidecar_path(weights))?;
        Self::load_with_config(weights, &cfg, device)
    }

    pub fn load_with_config(weights: &Path, cfg: &Config, device: Device) -> Result<Self, WeightsError> {
        let model = Self::new_init(cfg, device, 0)?;
        weights::load_strict(&model.vs, weights, "")?;
        Ok(model)
    }

    /// Load a TF++ backbone checkpoint (bare TF++ keys, as in `tfpp_backbone_state_dict.tsv`) into `backbone.*`.
    /// A folded model is folded again from the new weights.
    pub fn load_backbone(&mut self, path: &Path) -> Result<(), WeightsError> {
        weights::load_strict(&self.vs, path, "backbone.")?;
        if self.net.backbone.is_folded() {
            self.net.backbone.fold_batchnorm();
        }
        Ok(())
    }

    /// Write `weights` and its YAML sidecar.
    pub fn save(&self, weights_path: &Path) -> Result<(), WeightsError> {
        weights::save(&self.vs, weights_path, "")?;
        let side = weights::sidecar_path(weights_path);
        let yaml = serde_yaml::to_string(self.net.config()).map_err(|e| WeightsError::Config { path: side.clone(), msg: e.to_string() })?;
        std::fs::write(&side, yaml).map_err(|e| WeightsError::Config { path: side, msg: e.to_string() })
    }

    /// Switch to fp16 on CUDA / bf16 on CPU when the config asks for it.
    pub fn apply_runtime(&mut self) {
        let rt = &self.net.config().runtime;
        if !self.device.is_cuda() && rt.bf16_on_cpu {
            self.vs.bfloat16();
        }
        if self.device.is_cuda() {
            if rt.half_on_cuda {
                self.vs.half();
            }
            if rt.cudnn_benchmark {
                tch::Cuda::cudnn_set_benchmark(true);
            }
        }
    }

    /// Fold the backbone's BatchNorms into its convolutions for inference. Training must not: the folded weights
    /// are copies that an optimiser step would not update.
    pub fn fold_for_inference(&mut self) {
        self.net.backbone.fold_batchnorm();
    }

    /// Trainable parameter count under `prefix` (buffers excluded).
    pub fn num_params(&self, prefix: &str) -> i64 {
        self.vs.variables().iter().filter(|(k, v)| k.starts_with(prefix) && v.requires_grad()).map(|(_, v)| v.numel() as i64).sum()
    }
}

/// Where a model's weights come from.
#[derive(Debug, Clone, PartialEq)]
pub enum WeightsSource {
    /// A safetensors file with its YAML sidecar.
    File(PathBuf),
    /// Freshly initialised, untrained weights of a preset, seeded: benchmarks, tests and demos only.
    InitRandom { preset: String, seed: i64 },
}

/// How to load a model: the one loader behind the command line, the simulator's model agent and the node.
#[derive(Debug, Clone)]
pub struct LoadOptions {
    pub source: WeightsSource,
    pub device: Device,
    /// Run in bf16 on the CPU whatever the config's `runtime.bf16_on_cpu` says.
    pub force_bf16_on_cpu: bool,
    /// Override the config's `runtime.parallel_on_cpu`.
    pub parallel_on_cpu: Option<bool>,
}

impl LoadOptions {
    /// Load (or initialise) the model and switch it to its runtime precision. Returns the model and a line
    /// saying where its weights came from (`UNTRAINED ...` for an init).
    pub fn load(&self) -> Result<(Model, String), WeightsError> {
        let (mut model, origin) = match &self.source {
            WeightsSource::InitRandom { preset, seed } => {
                let cfg = Config::preset(preset).ok_or_else(|| WeightsError::Config { path: "<preset>".into(), msg: format!("unknown preset `{preset}` (have {:?})", Config::PRESETS) })?;
                (Model::new_init(&cfg, self.device, *seed)?, format!("UNTRAINED seeded init of preset `{preset}`"))
            }
            WeightsSource::File(path) => {
                if !path.exists() {
                    return Err(WeightsError::NotFound { path: path.clone() });
                }
                (Model::load(path, self.device)?, path.display().to_string())
            }
        };
        if self.force_bf16_on_cpu {
            model.net.set_runtime(|r| r.bf16_on_cpu = true);
        }
        if let Some(p) = self.parallel_on_cpu {
            model.net.set_runtime(|r| r.parallel_on_cpu = p);
        }
        model.apply_runtime();
        model.fold_for_inference();
        Ok((model, origin))
    }
}

/// `cpu`, `cuda` or `cuda:N`; CUDA only when libtorch has it.
pub fn parse_device(s: &str) -> Result<Device, WeightsError> {
    let bad = |msg: String| WeightsError::Device { device: s.to_string(), msg };
    let d = match s {
        "cpu" => Device::Cpu,
        "cuda" => Device::Cuda(0),
        s if s.starts_with("cuda:") => Device::Cuda(s[5..].parse().map_err(|_| bad("expected cuda:N".into()))?),
        _ => return Err(bad("expected cpu, cuda or cuda:N".into())),
    };
    if d.is_cuda() && !tch::Cuda::is_available() {
        return Err(bad("CUDA is not available to libtorch".into()));
    }
    Ok(d)
}

/// Read a model config YAML; errors name the file.
pub fn load_config(path: &Path) -> Result<Config, WeightsError> {
    let text = std::fs::read_to_string(path).map_err(|e| WeightsError::Config { path: path.into(), msg: e.to_string() })?;
    let cfg: Config = serde_yaml::from_str(&text).map_err(|e| WeightsError::Config { path: path.into(), msg: e.to_string() })?;
    cfg.validate().map_err(|msg| WeightsError::Config { path: path.into(), msg })?;
    Ok(cfg)
}
