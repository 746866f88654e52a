//! `endfuser` command line: infer, bench, features, scene.
use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use endfuser::frames::{yaw_carla_to_ros, XyRos};
use endfuser::model::{Config, DdimSampler, Model};
use endfuser::pipeline::{Pipeline, SamplingConfig, SensorFrame, StageTimes};
use endfuser::planning::{quantile_sorted, PlanningConfig, Selection, SpeedSource, Trajectory};
use endfuser::preprocess::lidar::xyz_f32_fields;
use endfuser::preprocess::{files, CloudView, Encoding, ImageView, LidarConfig};
use endfuser::scene;
use serde_json::json;
use std::path::{Path, PathBuf};
use tch::{Device, Tensor};

#[path = "cli/sim.rs"]
mod sim_cli;

/// The weights the tools use when none are given.
const DEFAULT_WEIGHTS: &str = "weights/lite.safetensors";

#[derive(Parser)]
#[command(name = "endfuser", version, about = "EnDfuser diffusion-ensemble planner (TransFuser++ backbone) on libtorch")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Plan one frame from an image file and a point-cloud file; prints JSON.
    Infer(InferArgs),
    /// The paper's runtime table (steps × N) with a per-stage split.
    Bench(BenchArgs),
    /// Parity tool: dump backbone stages, memory and one DDIM run to safetensors.
    Features(FeaturesArgs),
    /// The ROS 2 node (also installed as `endfuser_node`): `endfuser node --ros-args --params-file f.yaml ...`
    Node {
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
    },
    /// The synthetic world: towns, pictures, TF++-layout data, closed-loop evaluation, the ROS 2 world node.
    Sim {
        #[command(subcommand)]
        cmd: sim_cli::SimCmd,
    },
    /// Train EnDfuser on TF++-layout data (ours from `sim collect`, or the public TF++ dataset).
    Train(TrainArgs),
    /// Print a preset's model config as YAML (the format of the weights sidecar).
    Config {
        #[arg(default_value = "lite")]
        preset: String,
    },
    /// Write the generated static test scene (camera PNG + KITTI .bin point cloud).
    Scene {
        #[arg(long, default_value = "results/scene")]
        out_dir: PathBuf,
    },
}

#[derive(Args, Clone)]
struct ModelArgs {
    /// safetensors weights with a YAML sidecar (same stem, .yaml).
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Use freshly initialised (untrained) weights of this preset instead of a weights file.
    #[arg(long, value_name = "PRESET")]
    init_random: Option<String>,
    /// cpu, cuda or cuda:N
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Intra-op CPU threads (default: libtorch's choice, all cores).
    #[arg(long)]
    threads: Option<i32>,
    /// Override the config's runtime.bf16_on_cpu.
    #[arg(long)]
    bf16: bool,
}

#[derive(Args)]
struct InferArgs {
    #[command(flatten)]
    model: ModelArgs,
    /// Camera image (png or jpg), any size; resized to the model input.
    #[arg(long)]
    image: PathBuf,
    /// Point cloud in the LiDAR frame: KITTI .bin (4 × f32), .npy (N × ≥3) or .pcd (ascii/binary).
    #[arg(long)]
    points: PathBuf,
    /// LiDAR → base_link mount pose "x,y,z,roll,pitch,yaw" (m, rad; REP-103).
    #[arg(long, default_value = "0,0,2.5,0,0,0")]
    lidar_extrinsics: String,
    /// Target point "x,y" in base_link (REP-103: x forward, y left), metres.
    #[arg(long, allow_hyphen_values = true)]
    target: String,
    /// Ego speed, m/s.
    #[arg(long, default_value_t = 0.0)]
    speed: f64,
    #[command(flatten)]
    sampling: SamplingArgs,
    #[arg(long, short)]
    output: Option<PathBuf>,
}

#[derive(Args, Clone)]
struct SamplingArgs {
    /// Number of candidates N (default: the model config's).
    #[arg(long)]
    candidates: Option<i64>,
    /// DDIM steps S (default: the model config's).
    #[arg(long)]
    steps: Option<i64>,
    #[arg(long)]
    eta: Option<f64>,
    #[arg(long, default_value_t = 0)]
    seed: i64,
    /// Safety threshold λ on σ²_s, or "none".
    #[arg(long, default_value = "0.4")]
    lambda: String,
    /// random, medoid or mean
    #[arg(long, default_value = "random")]
    selection: String,
    /// The desired speed: `selected` (the chosen candidate's, as the paper) or `median` (over all candidates).
    #[arg(long, default_value = "selected")]
    speed_from: String,
}

#[derive(Args)]
struct BenchArgs {
    #[command(flatten)]
    model: ModelArgs,
    #[arg(long, default_value_t = 20)]
    runs: usize,
    #[arg(long, default_value_t = 3)]
    warmup: usize,
    /// Write the table as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Points in the synthetic sweep.
    #[arg(long, default_value_t = 30000)]
    points: usize,
    /// Run only this row, "STEPS,N" (e.g. 2,1 to time the backbone with a negligible decoder).
    #[arg(long)]
    only: Option<String>,
}

#[derive(Args)]
struct TrainArgs {
    /// Dataset roots (searched for TF++ route folders).
    #[arg(long, required = true, num_args = 1..)]
    data: Vec<PathBuf>,
    /// Validation roots (default: every 10th route of --data is held out).
    #[arg(long, num_args = 1..)]
    val_data: Vec<PathBuf>,
    #[arg(long, default_value = "runs/lite")]
    out: PathBuf,
    #[arg(long, default_value = "lite")]
    preset: String,
    #[arg(long, default_value_t = 10)]
    epochs: usize,
    #[arg(long, default_value_t = 16)]
    batch_size: i64,
    /// Noisy copies of each label per backbone pass.
    #[arg(long, default_value_t = 4)]
    noises_per_frame: i64,
    #[arg(long, default_value_t = 3e-4)]
    lr: f64,
    #[arg(long, default_value_t = 0.01)]
    weight_decay: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Colour augmentation strength (0 = off).
    #[arg(long, default_value_t = 0.2)]
    color_jitter: f64,
    /// Camera-shift augmentation: chance of training on a frame's `rgb_augmented/` twin (TF++: 0.5; 0 = off, for
    /// data collected with --no-shift-camera).
    #[arg(long, default_value_t = 0.5)]
    shift_augment: f64,
    /// Std (m/s) of the Gaussian noise on the ego-speed input in training, against copycat (0 = off).
    #[arg(long, default_value_t = 1.0)]
    speed_noise: f64,
    /// Extra copies per epoch of every frame where the car stands and the expert drives off (0 = off).
    #[arg(long, default_value_t = 0)]
    oversample_pull_away: usize,
    /// Extra copies per epoch of every turning frame: the target point --turn-min-deg or more off the heading
    /// (0 = off).
    #[arg(long, default_value_t = 0)]
    oversample_turns: usize,
    /// Extra copies per epoch of the left-turning frames only, on top of --oversample-turns (0 = off).
    #[arg(long, default_value_t = 0)]
    oversample_left_turns: usize,
    /// The target bearing (°, to either side) from which --oversample-turns (and --oversample-left-turns) counts a
    /// frame as turning.
    #[arg(long, default_value_t = 30.0)]
    turn_min_deg: f64,
    /// Extra copies per epoch of every frame where the expert stops for the vehicle ahead (0 = off).
    #[arg(long, default_value_t = 0)]
    oversample_vehicle_stops: usize,
    /// Train on every Nth sample of each training route (validation keeps all): the cache holds every training
    /// frame (and its camera-shift twin) in memory. 0 is refused.
    #[arg(long, default_value = "1")]
    frame_stride: std::num::NonZeroUsize,
    /// Leave out every frame whose first hazard is a red light within 10 m: with the lamps hidden from the sensors
    /// (sim --hide-light-heads) those stops have no visible cause.
    #[arg(long)]
    drop_red_light_frames: bool,
    /// Epochs (counted from 0) at whose start the learning rate is multiplied by --lr-gamma (TF++'s MultiStepLR).
    #[arg(long, value_delimiter = ',', default_values_t = [30usize, 40])]
    lr_milestones: Vec<usize>,
    #[arg(long, default_value_t = 0.1)]
    lr_gamma: f64,
    /// Initialise backbone.* from a TF++ checkpoint (safetensors with TF++ names).
    #[arg(long)]
    init_backbone: Option<PathBuf>,
    /// Continue from <out>/checkpoint.safetensors.
    #[arg(long)]
    resume: bool,
    /// Stop after the epoch that passes this wall-time budget.
    #[arg(long)]
    max_minutes: Option<f64>,
    /// Stop after this many optimiser steps (mid-epoch, no validation; final.safetensors is still written).
    #[arg(long)]
    max_steps: Option<u64>,
    #[arg(long, default_value_t = 256)]
    val_frames: i64,
    /// Also use routes whose expert score is below 100.
    #[arg(long)]
    all_routes: bool,
    /// Ship an exponential moving average of the weights with this per-step decay (e.g. 0.999; 0 = off): it is
    /// validated next to the raw weights and written as final.safetensors (the raw ones as final_raw.safetensors).
    #[arg(long, default_value_t = 0.0)]
    ema_decay: f64,
    /// Weight of the auxiliary BEV semantic cross-entropy (TF++'s `loss_bev_semantic`, on `bev_semantics/`) next to
    /// the x0 loss; 0 = off. Needs a model with the head (`--preset lite_bev`, `aux.bev_semantic`) and data with
    /// the labels.
    #[arg(long, default_value_t = 0.0)]
    bev_semantic_weight: f64,
    /// Weigh each waypoint coordinate's x0 error by its range, so that the loss weighs metres as a model with the
    /// global range does, whatever `diffusion.waypoint_ranges` (no effect without them).
    #[arg(long)]
    metric_loss: bool,
    /// The trainer before stop 23, which wrote the shipped weights: libtorch's AdamW (moments not saved, so
    /// --resume restarts them) and the generators seeded once per run. `train_lite.sh` uses it to rewrite
    /// weights/lite.safetensors bit for bit; without it, --resume continues a run exactly.
    #[arg(long)]
    libtorch_adamw: bool,
    /// cpu, cuda or cuda:N (default: cuda when available).
    #[arg(long)]
    device: Option<String>,
    #[arg(long)]
    threads: Option<i32>,
}

fn train(a: TrainArgs) -> Result<()> {
    if let Some(t) = a.threads {
        tch::set_num_threads(t);
    }
    let device = match &a.device {
        Some(d) => endfuser::cli_device(d)?,
        None => Device::cuda_if_available(),
    };
    let cfg = endfuser::train::TrainConfig {
        data: a.data,
        val_data: a.val_data,
        out: a.out.clone(),
        preset: a.preset,
        epochs: a.epochs,
        batch_size: a.batch_size,
        noises_per_frame: a.noises_per_frame,
        lr: a.lr,
        weight_decay: a.weight_decay,
        seed: a.seed,
        color_jitter: a.color_jitter,
        shift_augment: a.shift_augment,
        speed_noise: a.speed_noise,
        oversample_pull_away: a.oversample_pull_away,
        oversample_turns: a.oversample_turns,
        oversample_vehicle_stops: a.oversample_vehicle_stops,
        frame_stride: a.frame_stride.get(),
        drop_red_light_frames: a.drop_red_light_frames,
        oversample_left_turns: a.oversample_left_turns,
        turn_min_deg: a.turn_min_deg,
        lr_milestones: a.lr_milestones,
        lr_gamma: a.lr_gamma,
        init_backbone: a.init_backbone,
        max_minutes: a.max_minutes,
        max_steps: a.max_steps,
        val_frames: a.val_frames,
        all_routes: a.all_routes,
        ema_decay: a.ema_decay,
        bev_semantic_weight: a.bev_semantic_weight,
        metric_loss: a.metric_loss,
        libtorch_adamw: a.libtorch_adamw,
        ..Default::default()
    };
    log::info!("training on {device:?}");
    let last = endfuser::train::train(&cfg, device, a.resume)?;
    println!("wrote {} (metrics in {})", last.display(), a.out.join("metrics.jsonl").display());
    let plot = Path::new("launch_scripts/plot_training.py");
    let py = Path::new(".venv/bin/python");
    if plot.exists() && py.exists() {
        let st = std::process::Command::new(py).arg(plot).arg(a.out.join("metrics.jsonl")).arg(a.out.join("curves.png")).status();
        if !st.is_ok_and(|s| s.success()) {
            log::warn!("plotting the curves failed ({})", plot.display());
        }
    }
    Ok(())
}

#[derive(Args)]
struct FeaturesArgs {
    #[command(flatten)]
    model: ModelArgs,
    /// A TF++ backbone checkpoint (TF++ keys) to load into `backbone.*` after building the model.
    #[arg(long)]
    backbone: Option<PathBuf>,
    /// safetensors with `image` (1,3,H,W; RGB 0..255), `lidar` (1,1,256,256), `target_point` (1,2; CARLA ego, m),
    /// `speed` (1,1; m/s) and optionally `noise` (N,8,2) for the DDIM run.
    #[arg(long)]
    inputs: PathBuf,
    #[arg(long)]
    output: PathBuf,
    #[command(flatten)]
    sampling: SamplingArgs,
}

fn parse_floats<const N: usize>(s: &str, what: &str) -> Result<[f64; N]> {
    let v: Vec<f64> = s.split(',').map(|x| x.trim().parse::<f64>()).collect::<Result<_, _>>().with_context(|| format!("{what}: `{s}`"))?;
    v.try_into().map_err(|_| anyhow::anyhow!("{what}: expected {N} comma-separated numbers, got `{s}`"))
}

/// Returns the model and a description of where its weights came from.
fn load_model(a: &ModelArgs) -> Result<(Model, String)> {
    if let Some(t) = a.threads {
        tch::set_num_threads(t);
    }
    let device = endfuser::cli_device(&a.device)?;
    if device.is_cuda() && !tch::Cuda::is_available() {
        bail!("--device {} requested but CUDA is not available to libtorch", a.device);
    }
    let (mut model, origin) = match (&a.weights, &a.init_random) {
        (Some(_), Some(_)) => bail!("give either --weights or --init-random, not both"),
        (None, Some(preset)) => {
            let cfg = Config::preset(preset).with_context(|| format!("unknown preset `{preset}` (have {:?})", Config::PRESETS))?;
            (Model::new_init(&cfg, device, 0)?, format!("UNTRAINED seeded init of preset `{preset}`"))
        }
        (w, None) => {
            let path = w.clone().unwrap_or_else(|| PathBuf::from(DEFAULT_WEIGHTS));
            if !path.exists() {
                bail!("weights file {} not found; train one (launch_scripts/train_lite.sh) or pass --init-random <preset> for untrained weights", path.display());
            }
            (Model::load(&path, device)?, path.display().to_string())
        }
    };
    if a.bf16 {
        model.net.set_runtime(|r| r.bf16_on_cpu = true);
    }
    model.apply_runtime();
    Ok((model, origin))
}

fn sampling_config(model: &Model, s: &SamplingArgs) -> SamplingConfig {
    let d = &model.net.config().diffusion;
    SamplingConfig { num_candidates: s.candidates.unwrap_or(d.num_candidates), ddim_steps: s.steps.unwrap_or(d.ddim_steps), eta: s.eta.unwrap_or(d.eta), seed: Some(s.seed) }
}

fn planning_config(s: &SamplingArgs) -> Result<PlanningConfig> {
    let lambda = match s.lambda.as_str() {
        "none" | "off" => None,
        v => Some(v.parse::<f64>().with_context(|| format!("--lambda `{v}`"))?),
    };
    let selection: Selection = s.selection.parse().map_err(anyhow::Error::msg)?;
    let speed_source: SpeedSource = s.speed_from.parse().map_err(anyhow::Error::msg)?;
    Ok(PlanningConfig { lambda, selection, speed_source, seed: s.seed as u64, ..Default::default() })
}

fn to_ros(t: &Trajectory) -> Vec<[f32; 2]> {
    t.iter().map(|p| endfuser::frames::carla_xy_to_ros(*p)).collect()
}

fn infer(a: InferArgs) -> Result<()> {
    let (model, origin) = load_model(&a.model)?;
    if origin.starts_with("UNTRAINED") {
        log::warn!("running with {origin}: the candidates are not a driving policy");
    }
    let img = image::open(&a.image).with_context(|| format!("reading image {}", a.image.display()))?.to_rgb8();
    let points = files::load_points(&a.points)?;
    let e = parse_floats::<6>(&a.lidar_extrinsics, "--lidar-extrinsics")?;
    let lidar = LidarConfig { extrinsics: endfuser::preprocess::lidar::Extrinsics { translation: [e[0], e[1], e[2]], rpy: [e[3], e[4], e[5]] }, ..Default::default() };
    let tp = parse_floats::<2>(&a.target, "--target")?;
    let sampling = sampling_config(&model, &a.sampling);
    let preset = model.net.config().name.clone();
    let mut pipe = Pipeline::new(model, sampling.clone(), lidar, planning_config(&a.sampling)?)?;
    let fields = xyz_f32_fields();
    let n = (points.len() / 12) as u32;
    let frame = SensorFrame {
        image: ImageView { width: img.width(), height: img.height(), step: img.width() * 3, encoding: Encoding::Rgb8, data: img.as_raw() },
        cloud: CloudView { width: n, height: 1, point_step: 12, row_step: 12 * n, fields: &fields, is_bigendian: false, data: &points },
        pose: None,
        target: XyRos { x: tp[0] as f32, y: tp[1] as f32 },
        speed: a.speed,
        stamp_s: None,
    };
    let r = pipe.run(&frame)?;
    let p = &r.plan;
    let out = json!({
        "frame": "base_link (REP-103: x forward, y left, metres); yaws in degrees, positive = left",
        "weights": origin,
        "preset": preset,
        "num_candidates": sampling.num_candidates,
        "ddim_steps": sampling.ddim_steps,
        "eta": sampling.eta,
        "seed": sampling.seed,
        "waypoint_dt_s": 0.25,
        "candidates": r.candidates.iter().map(to_ros).collect::<Vec<_>>(),
        "speeds": p.speeds,
        "yaws_deg": p.yaws_deg.iter().map(|y| yaw_carla_to_ros(*y)).collect::<Vec<_>>(),
        "uncertainty": p.uncertainty,
        "lambda": pipe.planner.cfg.lambda,
        "safety_brake": p.safety_brake,
        "selection": a.sampling.selection,
        "speed_from": a.sampling.speed_from,
        "selected_index": p.selected,
        "chosen": to_ros(&p.chosen),
        "planned_speed": p.planned_speed,
        "desired_speed": p.desired_speed,
        "control": {"steer": p.control.steer, "throttle": p.control.throttle, "brake": p.control.brake,
                    "convention": "carla_msgs/CarlaEgoVehicleControl: steer positive = right"},
        "twist": {"linear_x": p.twist.linear_x, "angular_z": p.twist.angular_z},
        "lidar": r.cloud,
        "timing_ms": r.times,
    });
    let text = serde_json::to_string_pretty(&out)?;
    match a.output {
        Some(path) => std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?,
        None => println!("{text}"),
    }
    Ok(())
}

fn median_of(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    quantile_sorted(v, 0.5)
}

fn bench(a: BenchArgs) -> Result<()> {
    let (model, origin) = load_model(&a.model)?;
    let cfg = model.net.config().clone();
    let device = a.model.device.clone();
    let image = scene::camera_bgra();
    let pts = scene::lidar_xyzi(a.points.saturating_sub(scene::OBJECT_POINTS));
    let cloud = scene::pack(&pts);
    let fields = scene::xyzi_fields();
    let frame = SensorFrame {
        image: ImageView { width: scene::WIDTH, height: scene::HEIGHT, step: scene::WIDTH * 4, encoding: Encoding::Bgra8, data: &image },
        cloud: CloudView { width: pts.len() as u32, height: 1, point_step: 16, row_step: 16 * pts.len() as u32, fields: &fields, is_bigendian: false, data: &cloud },
        pose: None,
        target: XyRos { x: 20.0, y: 1.0 },
        speed: 4.0,
        stamp_s: None,
    };
    let mut configs: Vec<(i64, i64)> = vec![(2, 128), (4, 128), (8, 128), (16, 128), (2, 1), (2, 256)];
    if let Some(only) = &a.only {
        let v = parse_floats::<2>(only, "--only")?;
        configs = vec![(v[0] as i64, v[1] as i64)];
    }
    let mut pipe = Pipeline::new(model, SamplingConfig { num_candidates: 128, ddim_steps: 2, eta: 0.0, seed: Some(0) }, LidarConfig::default(), PlanningConfig::default())?;
    println!("endfuser bench: preset `{}`, device {device}, weights: {origin}", cfg.name);
    println!("input: {}x{} bgra8 image, {}-point cloud; {} warm-up + {} timed runs per row; times in ms", scene::WIDTH, scene::HEIGHT, pts.len(), a.warmup, a.runs);
    println!("{:>5} {:>5} | {:>9} {:>9} {:>8} | {:>10} {:>9} {:>8} {:>8}", "steps", "N", "median", "p90", "FPS", "preprocess", "backbone", "decoder", "post");
    let mut rows = vec![];
    for (steps, n) in configs {
        pipe.set_sampling(SamplingConfig { num_candidates: n, ddim_steps: steps, eta: 0.0, seed: Some(0) })?;
        for _ in 0..a.warmup {
            pipe.run(&frame)?;
        }
        let times: Vec<StageTimes> = (0..a.runs).map(|_| pipe.run(&frame).map(|r| r.times)).collect::<Result<_, _>>()?;
        let mut total: Vec<f64> = times.iter().map(|t| t.total_ms()).collect();
        total.sort_by(f64::total_cmp);
        let med = quantile_sorted(&total, 0.5);
        let p90 = quantile_sorted(&total, 0.9);
        let stage = |f: fn(&StageTimes) -> f64| median_of(&mut times.iter().map(f).collect::<Vec<_>>());
        let (pre, bb, dec, post) = (stage(|t| t.preprocess_ms), stage(|t| t.backbone_ms), stage(|t| t.decoder_ms), stage(|t| t.postprocess_ms));
        println!("{steps:>5} {n:>5} | {med:>9.2} {p90:>9.2} {:>8.2} | {pre:>10.2} {bb:>9.2} {dec:>8.2} {post:>8.2}", 1000.0 / med);
        rows.push(json!({"steps": steps, "n": n, "median_ms": med, "p90_ms": p90, "fps": 1000.0 / med,
            "stage_median_ms": {"preprocess": pre, "backbone": bb, "decoder": dec, "postprocess": post}}));
    }
    let med = |s: i64, n: i64| rows.iter().find(|r| r["steps"] == s && r["n"] == n).map(|r| r["median_ms"].as_f64().unwrap());
    let ratio = med(2, 128).zip(med(2, 1)).map(|(a, b)| a / b);
    if let Some(r) = ratio {
        println!("N=128 vs N=1 at S=2: {r:.3}x");
    }
    if let Some(path) = a.json {
        let out = json!({"preset": cfg.name, "device": device, "weights": origin, "threads": tch::get_num_threads(),
            "runs": a.runs, "warmup": a.warmup, "points": pts.len(), "rows": rows, "n128_vs_n1": ratio});
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir)?;
        }
        std::fs::write(&path, serde_json::to_string_pretty(&out)?)?;
        println!("wrote {}", path.display());
    }
    Ok(())
}

fn features(a: FeaturesArgs) -> Result<()> {
    let (model, _) = load_model(&a.model)?;
    if let Some(b) = &a.backbone {
        model.load_backbone(b)?;
    }
    let inputs: std::collections::HashMap<String, Tensor> = Tensor::read_safetensors(&a.inputs).with_context(|| format!("reading {}", a.inputs.display()))?.into_iter().collect();
    let get = |k: &str| inputs.get(k).map(|t| t.to_device(model.device)).with_context(|| format!("{}: no tensor `{k}`", a.inputs.display()));
    let (image, lidar, tp, speed) = (get("image")?, get("lidar")?, get("target_point")?, get("speed")?);
    let s = sampling_config(&model, &a.sampling);
    let d = &model.net.config().diffusion;
    let sampler = DdimSampler::new(&model.net.schedule, s.ddim_steps, s.eta, d.clip_sample)?;
    let mut out: Vec<(String, Tensor)> = vec![];
    tch::no_grad(|| -> Result<()> {
        let enc = model.net.encode(&image, &lidar, &tp, &speed);
        for (i, (im, li)) in enc.backbone.stage_image.iter().zip(&enc.backbone.stage_lidar).enumerate() {
            out.push((format!("stage{i}.image"), im.shallow_clone()));
            out.push((format!("stage{i}.lidar"), li.shallow_clone()));
        }
        out.push(("lidar_features".into(), enc.backbone.lidar_features.shallow_clone()));
        out.push(("image_grid".into(), enc.backbone.image_grid.shallow_clone()));
        if let Some(bev) = model.net.backbone.bev_features(&enc.backbone.lidar_features) {
            out.push(("bev_features".into(), bev));
        }
        if let Some(logits) = model.net.bev_semantic_logits(&enc.backbone.lidar_features) {
            out.push(("bev_semantic".into(), logits));
        }
        out.push(("memory".into(), enc.memory.tokens.shallow_clone()));
        tch::manual_seed(s.seed.unwrap_or(0));
        let noise = inputs.get("noise");
        let n = noise.map(|z| z.size()[0]).unwrap_or(s.num_candidates);
        out.push(("candidates".into(), model.net.sample(&enc.memory, n, &sampler, noise)));
        Ok(())
    })?;
    let out: Vec<(String, Tensor)> = out.into_iter().map(|(k, t)| (k, t.to_device(Device::Cpu).to_kind(tch::Kind::Float).contiguous())).collect();
    Tensor::write_safetensors(&out, &a.output).with_context(|| format!("writing {}", a.output.display()))?;
    eprintln!("wrote {} tensors to {}", out.len(), a.output.display());
    Ok(())
}

fn write_scene(dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir)?;
    let bgra = scene::camera_bgra();
    let rgb: Vec<u8> = bgra.chunks_exact(4).flat_map(|p| [p[2], p[1], p[0]]).collect();
    image::RgbImage::from_raw(scene::WIDTH, scene::HEIGHT, rgb).context("scene image")?.save(dir.join("camera.png"))?;
    std::fs::write(dir.join("lidar.bin"), scene::pack(&scene::lidar_xyzi(30_000 - scene::OBJECT_POINTS)))?;
    println!("wrote {}/camera.png and {}/lidar.bin (KITTI x,y,z,intensity; LiDAR frame, sensor 2.5 m up)", dir.display(), dir.display());
    Ok(())
}

fn main() -> Result<()> {
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("info")).init();
    match Cli::parse().cmd {
        Cmd::Infer(a) => infer(a),
        Cmd::Bench(a) => bench(a),
        Cmd::Features(a) => features(a),
        Cmd::Scene { out_dir } => write_scene(&out_dir),
        Cmd::Sim { cmd } => sim_cli::run(cmd),
        Cmd::Node { args } => endfuser::ros::node::run(args),
        Cmd::Train(a) => train(a),
        Cmd::Config { preset } => {
            let cfg = Config::preset(&preset).with_context(|| format!("unknown preset `{preset}` (have {:?})", Config::PRESETS))?;
            print!("{}", serde_yaml::to_string(&cfg)?);
            Ok(())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn train_args(extra: &[&str]) -> Result<TrainArgs, clap::Error> {
        let argv = ["endfuser", "train", "--data", "d", "--out", "o"].iter().chain(extra).copied();
        match Cli::try_parse_from(argv)?.cmd {
            Cmd::Train(a) => Ok(a),
            _ => unreachable!("parsed `train` as another command"),
        }
    }

    #[test]
    fn frame_stride_defaults_to_one_and_refuses_zero() {
        assert_eq!(train_args(&[]).unwrap().frame_stride.get(), 1);
        assert_eq!(train_args(&["--frame-stride", "3"]).unwrap().frame_stride.get(), 3);
        let err = train_args(&["--frame-stride", "0"]).err().expect("a stride of 0 must be refused");
        assert!(err.to_string().contains("--frame-stride"), "the error names the flag: {err}");
    }
}
