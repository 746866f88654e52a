//! `endfuser sim town|sample|collect|drive`: the synthetic world's pictures, TF++-layout data collection and the
//! world as a ROS 2 node (`sim eval` is in `eval.rs`).
use super::common::{ModelArgs, WorldArgs};
use anyhow::{Context, Result};
use clap::{Args, Subcommand, ValueEnum};
use endfuser::sim::collect::{collect_routes, CameraShift, CollectPlan};
use endfuser::sim::{geometry::EgoPose, pictures, town::{Town, TownConfig}};
use std::path::{Path, PathBuf};

/// Who drives `sim collect`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Policy {
    /// The privileged expert.
    Expert,
    /// DAgger: the EnDfuser weights of --weights drive without the safety rule, the expert labels every saved frame
    /// by its rollout from that state (implies --rollout-labels).
    Model,
}

#[derive(Subcommand)]
pub enum SimCmd {
    /// PNG of a seeded town with a few routes (lane lines, target points ~30 m apart, lights red, stop signs white).
    Town {
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value_t = 4)]
        routes: usize,
        #[arg(long, default_value = "results/town.png")]
        out: PathBuf,
    },
    /// Drive routes with the expert and write them in the TF++ dataset layout (parallel across routes).
    Collect(CollectArgs),
    /// Drive the standard evaluation routes (held-out towns) and write the results JSON + Markdown table.
    Eval(super::eval::EvalArgs),
    /// The results of a sharded evaluation from its shards' files (`sim eval --shard K/N`): the same JSON and table
    /// as one unsharded run.
    Merge(super::eval::MergeArgs),
    /// PNG of a rendered sample at a route start: the camera image above the LiDAR BEV.
    Sample {
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value = "results/sample.png")]
        out: PathBuf,
    },
    /// Run the world as a ROS 2 node: publishes the carla-ros-bridge topics and /clock, consumes carla_msgs/CarlaEgoVehicleControl,
    /// and steps synchronously at 20 Hz (`sim drive --ros-args -p town_seed:=100 ...`).
    Drive {
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
    },
}

#[derive(Args)]
pub struct CollectArgs {
    #[arg(long, default_value = "data")]
    out: PathBuf,
    #[arg(long, default_value_t = 4)]
    routes: usize,
    /// Town seeds are taken round-robin from 0..towns (the evaluation towns are 100–103).
    #[arg(long, default_value_t = 2)]
    towns: u64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value_t = 90.0)]
    seconds: f64,
    #[arg(long, default_value_t = 12)]
    vehicles: usize,
    #[arg(long, default_value_t = 6)]
    walkers: usize,
    /// Adversarial scenarios per route, kinds drawn at random (seeded).
    #[arg(long, default_value_t = 2)]
    scenarios: usize,
    #[arg(long, default_value_t = 2)]
    jobs: usize,
    /// Also write each drive as a rosbag2 (MCAP) with carla-ros-bridge topics.
    #[arg(long)]
    bag: bool,
    /// Skip TF++'s camera-shift copy (`rgb_augmented/`, a second render per saved frame).
    #[arg(long)]
    no_shift_camera: bool,
    /// The camera-shift copy's largest sideways move (m); TF++'s is 1.
    #[arg(long, default_value_t = CameraShift::TFPP.max_m)]
    shift_max_m: f64,
    /// The camera-shift copy's largest turn (degrees); TF++'s is 5.
    #[arg(long, default_value_t = CameraShift::TFPP.max_deg)]
    shift_max_deg: f64,
    /// DART-style recovery data: short seeded steering bursts knock the expert off the lane centre and its
    /// correction is recorded; a frame followed by a burst is flagged `expert_perturbed`, and the trainer skips
    /// samples whose label window holds one.
    #[arg(long)]
    perturb: bool,
    /// Who drives.
    #[arg(long, value_enum, default_value_t = Policy::Expert)]
    policy: Policy,
    /// Label every saved frame with the expert's 2 s rollout from a copy of the world (`expert_waypoints`)
    /// instead of the driven future.
    #[arg(long)]
    rollout_labels: bool,
    /// `--policy model`: infer every this many 20 Hz ticks, holding the control in between.
    #[arg(long, default_value_t = 2)]
    infer_every: usize,
    #[command(flatten)]
    model: ModelArgs,
    #[command(flatten)]
    world: WorldArgs,
}

fn save(img: image::RgbImage, out: &Path) -> Result<()> {
    if let Some(d) = out.parent() {
        std::fs::create_dir_all(d)?;
    }
    img.save(out).with_context(|| format!("writing {}", out.display()))?;
    println!("wrote {}", out.display());
    Ok(())
}

fn collect(a: CollectArgs) -> Result<()> {
    let model = match a.policy {
        Policy::Model => {
            let opts = a.model.options()?;
            if a.jobs > 1 && a.model.threads.is_none() {
                tch::set_num_threads(1);
            }
            Some(opts)
        }
        Policy::Expert => None,
    };
    let plan = CollectPlan {
        out: a.out.clone(),
        routes: a.routes,
        towns: a.towns,
        seed: a.seed,
        seconds: a.seconds,
        vehicles: a.vehicles,
        walkers: a.walkers,
        scenarios_per_route: a.scenarios,
        jobs: a.jobs,
        bag: a.bag,
        shift_camera: (!a.no_shift_camera).then_some(CameraShift { max_m: a.shift_max_m, max_deg: a.shift_max_deg }),
        perturb: a.perturb,
        model,
        rollout_labels: a.rollout_labels,
        infer_every: a.infer_every,
        noise: a.world.noise(),
        route_targets: a.world.route_targets,
    };
    let t0 = std::time::Instant::now();
    let results = collect_routes(&plan)?;
    let frames: usize = results.iter().map(|r| r.frames).sum();
    let ds = results.iter().map(|r| r.driving_score).sum::<f64>() / results.len().max(1) as f64;
    let secs = t0.elapsed().as_secs_f64();
    let policy = a.policy.to_possible_value().map(|v| v.get_name().to_string()).unwrap_or_default();
    println!("{} routes, {frames} saved frames in {secs:.1} s ({:.2} saved frames/s, {:.1} simulated ticks/s); {policy} mean DS {ds:.1}",
        results.len(), frames as f64 / secs, results.iter().map(|r| r.seconds / endfuser::sim::episode::DT).sum::<f64>() / secs);
    Ok(())
}

pub fn run(cmd: SimCmd) -> Result<()> {
    match cmd {
        SimCmd::Town { seed, routes, out } => {
            let town = Town::generate(TownConfig { seed, ..Default::default() });
            let rs: Vec<Vec<[f64; 2]>> = (0..routes as u64).map(|r| town.lane_route(&town.random_route(seed * 1000 + r, 3))).collect();
            save(pictures::town_map(&town, &rs, 0.5), &out)
        }
        SimCmd::Collect(a) => collect(a),
        SimCmd::Eval(a) => super::eval::run(a),
        SimCmd::Merge(a) => super::eval::merge(a),
        SimCmd::Sample { seed, out } => {
            let town = Town::generate(TownConfig { seed, ..Default::default() });
            let r = town.lane_route(&town.random_route(seed * 1000, 3));
            let (a, b) = (r[10], r[11]);
            let pose = EgoPose { x: a[0], y: a[1], yaw: (b[1] - a[1]).atan2(b[0] - a[0]) };
            save(pictures::sensor_sample(&town, &pose), &out)
        }
        SimCmd::Drive { args } => endfuser::sim::ros_bridge::run(args),
    }
}
