//! `endfuser sim eval` and `sim merge`: closed-loop evaluation on the held-out (or development) routes, whole or
//! in shards, through [`endfuser::sim::eval`].
use super::common::{ModelArgs, SamplingArgs, WorldArgs};
use anyhow::{Context, Result};
use clap::Args;
use endfuser::planning::{ControllerConfig, CreepConfig};
use endfuser::sim::eval::{AgentKind, EvalConfig, EvalOutcome, EvalSet, ModelSpec, Shard, ShardOutput};
use std::path::{Path, PathBuf};

#[derive(Args)]
pub struct EvalArgs {
    /// Who drives.
    #[arg(long, value_enum, default_value_t = AgentKind::Expert)]
    agent: AgentKind,
    #[arg(long, default_value = "results/eval_expert.json")]
    out: PathBuf,
    /// Background vehicles per route (default: 12 in a standard town, 24 in the long set's four-times-larger ones).
    #[arg(long)]
    vehicles: Option<usize>,
    /// Walkers per route (default: 6 in a standard town, scaled like the vehicles).
    #[arg(long)]
    walkers: Option<usize>,
    #[command(flatten)]
    model: ModelArgs,
    #[command(flatten)]
    sampling: SamplingArgs,
    /// The naïve baseline: subtract this many km/h from every desired speed (the paper's Fig. 4 uses 0.5 and 1).
    #[arg(long, default_value_t = 0.0)]
    naive_kmh: f64,
    /// The controller's stop threshold (m/s): full brake when the desired speed is below it. TF++'s 0.4 fits its
    /// speed classes, where a stop is exactly 0; the Algorithm 1 speed of a waypoint plan that stops is a few
    /// tenths of a m/s.
    #[arg(long, default_value_t = ControllerConfig::default().brake_speed)]
    brake_speed: f64,
    /// TF++'s creep override: after this many seconds standing still, 1 s at throttle ≥ 0.4 unless LiDAR points
    /// fill the box ahead; 0 = off. (Leaderboard 1.0 calls an agent blocked after 180 s below 0.1 m/s.)
    #[arg(long, default_value_t = 55.0)]
    creep_after_s: f64,
    /// Metres the car must cover before the creep's standstill clock restarts; 0 = TF++ (any frame above
    /// 0.1 m/s restarts it, so a crawl of a few cm at a time never creeps).
    #[arg(long, default_value_t = 0.0)]
    creep_reset_m: f64,
    /// The back-off from what holds the car: after this many seconds of throttle without moving, reverse; 0 = off.
    #[arg(long, default_value_t = CreepConfig::default().pinned_s)]
    pinned_s: f64,
    /// How long a back-off reverses (s), also when a creep is blocked by points ahead; 0 = TF++'s creep alone.
    #[arg(long, default_value_t = CreepConfig::default().back_off_s)]
    back_off_s: f64,
    /// Repetitions with different sampling seeds (seed, seed + 1, …); the table reports mean ± std.
    #[arg(long, default_value_t = 1)]
    reps: usize,
    /// Routes driven in parallel (each with its own model; torch gets one thread each).
    #[arg(long, default_value_t = 2)]
    jobs: usize,
    /// Infer every this many 20 Hz ticks, holding the control in between.
    #[arg(long, default_value_t = 1)]
    infer_every: usize,
    /// Only the first N routes of the evaluation set (a quick look; the standard set is all 20).
    #[arg(long)]
    routes: Option<usize>,
    /// Which routes.
    #[arg(long, value_enum, default_value_t = EvalSet::Test)]
    set: EvalSet,
    /// Log every inference frame's σ²_s with the ego position here (CSV); the towns' maps are written next to
    /// it (`<stem>_town<seed>.png` + `.json` with the pixel transform) for `tools/uncertainty_map.py`.
    #[arg(long)]
    uncertainty_log: Option<PathBuf>,
    /// Write the highest-σ²_s frames (BEV, candidates, speeds, yaws) here as JSON, for `tools/gallery.py`.
    #[arg(long)]
    gallery: Option<PathBuf>,
    /// Keep each finished route in this folder and reuse it on a rerun with the same settings and weights, so
    /// that a stopped evaluation goes on where it was (clear it after changing the code).
    #[arg(long)]
    route_dir: Option<PathBuf>,
    /// Drive only shard K of N (K from 0: the route runs whose number is K modulo N), as one task of a job array,
    /// and write what it drove to --out for `sim merge`, instead of the results.
    #[arg(long, value_name = "K/N")]
    shard: Option<Shard>,
    #[command(flatten)]
    world: WorldArgs,
}

/// `sim merge`: the results of a sharded evaluation, the same as one unsharded run of its settings gives.
#[derive(Args)]
pub struct MergeArgs {
    /// The shards' files (`sim eval --shard K/N --out FILE`), all N of them, in any order.
    #[arg(required = true)]
    shards: Vec<PathBuf>,
    #[arg(long, default_value = "results/eval_merged.json")]
    out: PathBuf,
    /// As `sim eval --uncertainty-log`.
    #[arg(long)]
    uncertainty_log: Option<PathBuf>,
    /// As `sim eval --gallery`.
    #[arg(long)]
    gallery: Option<PathBuf>,
}

pub fn run(a: EvalArgs) -> Result<()> {
    let t0 = std::time::Instant::now();
    let mut planning = a.sampling.planning();
    planning.naive_speed_reduction = a.naive_kmh / 3.6;
    planning.controller.brake_speed = a.brake_speed;
    planning.creep = CreepConfig { reset_m: a.creep_reset_m, pinned_s: a.pinned_s, back_off_s: a.back_off_s, ..CreepConfig::after(a.creep_after_s) };
    let model = match a.agent {
        AgentKind::Model => {
            let load = a.model.options()?;
            if a.jobs > 1 && a.model.threads.is_none() {
                tch::set_num_threads(1);
            }
            Some(ModelSpec { load, sampling: a.sampling.overrides() })
        }
        _ => None,
    };
    let cfg = EvalConfig {
        agent: a.agent,
        set: a.set,
        routes: a.routes,
        vehicles: a.vehicles,
        walkers: a.walkers,
        noise: a.world.noise(),
        route_targets: a.world.route_targets,
        reps: a.reps,
        jobs: a.jobs,
        infer_every: a.infer_every,
        planning,
        naive_kmh: a.naive_kmh,
        creep_after_s: a.creep_after_s,
        creep_reset_m: a.creep_reset_m,
        model,
        route_dir: a.route_dir,
        shard: a.shard,
    };
    if let Some(shard) = a.shard {
        let out = endfuser::sim::eval::run_shard(&cfg)?;
        write_json(&a.out, &out)?;
        println!("shard {}/{}: {} route runs in {:.1} s; wrote {}", shard.index, shard.count, out.len(), t0.elapsed().as_secs_f64(), a.out.display());
        return Ok(());
    }
    let outcome = endfuser::sim::eval::run(&cfg)?;
    write_outcome(&outcome, &a.out, a.uncertainty_log.as_deref(), a.gallery.as_deref())?;
    println!("evaluation took {:.1} s; wrote {} and {}", t0.elapsed().as_secs_f64(), a.out.display(), a.out.with_extension("md").display());
    Ok(())
}

pub fn merge(a: MergeArgs) -> Result<()> {
    let shards = a
        .shards
        .iter()
        .map(|p| -> Result<ShardOutput> { serde_json::from_slice(&std::fs::read(p).with_context(|| format!("reading {}", p.display()))?).with_context(|| format!("{} is no `sim eval --shard` output", p.display())) })
        .collect::<Result<Vec<_>>>()?;
    let outcome = endfuser::sim::eval::merge(shards)?;
    write_outcome(&outcome, &a.out, a.uncertainty_log.as_deref(), a.gallery.as_deref())?;
    println!("merged {} shards; wrote {} and {}", a.shards.len(), a.out.display(), a.out.with_extension("md").display());
    Ok(())
}

fn write_json<T: serde::Serialize>(path: &Path, value: &T) -> Result<()> {
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d)?;
    }
    std::fs::write(path, serde_json::to_string_pretty(value)?).with_context(|| format!("writing {}", path.display()))
}

/// The results JSON at `out`, its Markdown table beside it (printed too), and the logs asked for.
fn write_outcome(outcome: &EvalOutcome, out: &Path, uncertainty_log: Option<&Path>, gallery: Option<&Path>) -> Result<()> {
    if let Some(t) = outcome.results.get("timing_ms") {
        println!("timing: {t}");
    }
    write_json(out, &outcome.results)?;
    let md = outcome.markdown();
    std::fs::write(out.with_extension("md"), &md)?;
    print!("{md}");
    if let Some(path) = uncertainty_log {
        outcome.write_uncertainty_log(path)?;
    }
    if let Some(path) = gallery {
        outcome.write_gallery(path)?;
    }
    Ok(())
}
