//! Arguments shared by several subcommands: which model to run and how to sample and plan with it.
use anyhow::{Context, Result};
use clap::Args;
use endfuser::model::{parse_device, LoadOptions, Model, WeightsSource};
use endfuser::planning::{PlanningConfig, Selection, SpeedSource};
use endfuser::pipeline::SamplingOverrides;
use endfuser::sim::episode::{RouteTargets, SensorNoise};
use std::path::PathBuf;

/// The weights the tools use when none are given.
pub const DEFAULT_WEIGHTS: &str = "weights/lite_lamps.safetensors";

#[derive(Args, Clone)]
pub struct ModelArgs {
    /// safetensors weights with a YAML sidecar (same stem, .yaml).
    #[arg(long, conflicts_with = "init_random")]
    pub weights: Option<PathBuf>,
    /// Use freshly initialised (untrained) weights of this preset instead of a weights file.
    #[arg(long, value_name = "PRESET")]
    pub init_random: Option<String>,
    /// cpu, cuda or cuda:N
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Intra-op CPU threads (default: libtorch's choice, all cores).
    #[arg(long)]
    pub threads: Option<i32>,
    /// Override the config's runtime.bf16_on_cpu.
    #[arg(long)]
    pub bf16: bool,
    /// Split each frame over two threads (the backbone's two branches, two halves of the candidates), each with
    /// --threads intra-op threads: runtime.parallel_on_cpu.
    #[arg(long)]
    pub parallel: bool,
}

impl ModelArgs {
    /// Where the weights come from and on which device, after setting the thread count.
    pub fn options(&self) -> Result<LoadOptions> {
        if let Some(t) = self.threads {
            tch::set_num_threads(t);
        }
        let device = parse_device(&self.device).context("--device")?;
        let source = match &self.init_random {
            Some(preset) => WeightsSource::InitRandom { preset: preset.clone(), seed: 0 },
            None => WeightsSource::File(self.weights.clone().unwrap_or_else(|| PathBuf::from(DEFAULT_WEIGHTS))),
        };
        Ok(LoadOptions { source, device, force_bf16_on_cpu: self.bf16, parallel_on_cpu: self.parallel.then_some(true) })
    }

    /// The model and a line saying where its weights came from.
    pub fn load(&self) -> Result<(Model, String)> {
        let opts = self.options()?;
        opts.load().with_context(|| match &opts.source {
            WeightsSource::File(_) => "train weights (python -m endfuser_torch.recipe) or pass --init-random <preset> for untrained ones".to_string(),
            WeightsSource::InitRandom { .. } => "--init-random".to_string(),
        })
    }
}

/// The safety threshold λ on σ²_s, or no rule.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lambda(pub Option<f64>);

/// A number, or `none` / `off` for no rule.
fn parse_lambda(s: &str) -> Result<Lambda, String> {
    match s {
        "none" | "off" => Ok(Lambda(None)),
        v => v.parse::<f64>().map(|l| Lambda(Some(l))).map_err(|e| format!("`{v}`: {e} (a number, or none)")),
    }
}

#[derive(Args, Clone)]
pub struct SamplingArgs {
    /// Number of candidates N (default: the model config's).
    #[arg(long)]
    pub candidates: Option<i64>,
    /// DDIM steps S (default: the model config's).
    #[arg(long)]
    pub steps: Option<i64>,
    #[arg(long)]
    pub eta: Option<f64>,
    #[arg(long, default_value_t = 0)]
    pub seed: i64,
    /// Safety threshold λ on σ²_s, or "none".
    #[arg(long, default_value = "0.4", value_parser = parse_lambda)]
    pub lambda: Lambda,
    /// Which candidate is followed.
    #[arg(long, value_enum, default_value_t = Selection::Random)]
    pub selection: Selection,
    /// The desired speed: `selected` (the chosen candidate's, as the paper) or `median` (over all candidates).
    #[arg(long, value_enum, default_value_t = SpeedSource::Selected)]
    pub speed_from: SpeedSource,
}

impl SamplingArgs {
    pub fn overrides(&self) -> SamplingOverrides {
        SamplingOverrides { candidates: self.candidates, steps: self.steps, eta: self.eta, seed: self.seed }
    }

    pub fn planning(&self) -> PlanningConfig {
        PlanningConfig { lambda: self.lambda.0, selection: self.selection, speed_source: self.speed_from, seed: self.seed as u64, ..Default::default() }
    }
}

/// `N` comma-separated numbers.
pub fn parse_floats<const N: usize>(s: &str, what: &str) -> Result<[f64; N]> {
    let v: Vec<f64> = s.split(',').map(|x| x.trim().parse::<f64>()).collect::<Result<_, _>>().with_context(|| format!("{what}: `{s}`"))?;
    v.try_into().map_err(|_| anyhow::anyhow!("{what}: expected {N} comma-separated numbers, got `{s}`"))
}

/// How the world is made and sensed, beyond the route and traffic: sensor noise and ablations, and where the
/// route's target points go (`sim collect` and `sim eval` share these).
#[derive(Args, Clone, Copy)]
pub struct WorldArgs {
    /// Std of Gaussian LiDAR range noise, m (0: noiseless).
    #[arg(long, default_value_t = 0.0)]
    lidar_noise: f64,
    /// Std of Gaussian camera pixel noise, 8-bit levels (0: noiseless).
    #[arg(long, default_value_t = 0.0)]
    camera_noise: f64,
    /// Render no traffic-light heads (an ablation: the lights still govern traffic and the expert, the sensors do
    /// not see their lamps).
    #[arg(long)]
    hide_light_heads: bool,
    /// Where the route's target points go: `uniform` (about every 30 m, wherever that falls; the shipped data and
    /// Table 1) or `junctions` (also at every junction's entry and exit, as the leaderboard's global plan keeps them).
    #[arg(long, value_enum, default_value_t = RouteTargets::Uniform)]
    pub route_targets: RouteTargets,
}

impl WorldArgs {
    pub fn noise(&self) -> SensorNoise {
        SensorNoise { lidar_range_m: self.lidar_noise, camera_levels: self.camera_noise, hide_light_heads: self.hide_light_heads }
    }
}
