//! The closed-loop evaluation harness: drive an evaluation set with an agent, repeat with other sampling seeds,
//! aggregate the leaderboard way ([`super::scoring`]) and write the results JSON, the Markdown table and, on
//! request, the uncertainty log with its town maps and the gallery of the highest-variance frames.
use super::agents::model::{GalleryFrame, ModelAgent, UncertaintyRecord};
use super::agents::oracle::WaypointOracle;
use super::agents::ExpertAgent;
use super::episode::{drive, Agent, Episode, EpisodeConfig, Needs, RouteTargets, SensorNoise};
use super::scenarios::ScenarioKind;
use super::scoring::{aggregate, mean_std, route_table, RouteSummary};
use super::town::{Town, TownConfig};
use super::{parallel, pictures};
use crate::model::LoadOptions;
use crate::pipeline::{Pipeline, SamplingOverrides};
use crate::planning::PlanningConfig;
use anyhow::{Context, Result};
use serde::Serialize;
use serde_json::json;

/// One evaluation route: town seed, route seed and its scenario kinds.
pub type EvalRoute = (u64, u64, Vec<ScenarioKind>);

/// Which routes to drive.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum EvalSet {
    /// The held-out evaluation routes (towns 100–103): the reported numbers.
    Test,
    /// The same recipe in towns 200–203, for choosing settings without looking at the test routes.
    Dev,
    /// Longest6-like: one 1–2 km route in each of six larger held-out towns (300–305), six scenarios each.
    Long,
}

impl EvalSet {
    pub fn routes(self) -> Vec<EvalRoute> {
        match self {
            Self::Test => eval_set(),
            Self::Dev => dev_set(),
            Self::Long => long_set(),
        }
    }
}

/// Who drives.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum AgentKind {
    /// The rule-based expert (privileged).
    Expert,
    /// EnDfuser closed loop, in process.
    Model,
    /// Lane-centre waypoints at the expert's target speed through the model's controller: how much of the model's
    /// score the controller loses.
    Oracle,
}

/// The standard evaluation set: towns never used for training data (seeds 100–103), five fixed routes each, each
/// route with two of the five scenario kinds (every kind on eight routes).
pub fn eval_set() -> Vec<EvalRoute> {
    routes_in_towns(100)
}

/// The development set: the same recipe in four other unseen towns (seeds 200–203).
pub fn dev_set() -> Vec<EvalRoute> {
    routes_in_towns(200)
}

/// The long set: one route in each of the towns 300–305 ([`TownConfig::evaluation`]: 7 × 7 junctions, routes of
/// 12 hops or more, twice the standard traffic), each with six scenarios: the five kinds from a different
/// start, one of them twice, so that the set holds every kind seven or eight times, about as densely per km as
/// `test`.
pub fn long_set() -> Vec<EvalRoute> {
    let k = ScenarioKind::ALL;
    TownConfig::LONG_TOWNS.take(6).enumerate().map(|(r, t)| (t, t * 1000 + 1, (0..6).map(|j| k[(r + j) % 5]).collect())).collect()
}

fn routes_in_towns(first_town: u64) -> Vec<EvalRoute> {
    let k = ScenarioKind::ALL;
    (first_town..first_town + 4).flat_map(|t| (1..=5u64).map(move |r| (t, t * 1000 + r, vec![k[(r as usize - 1) % 5], k[(r as usize + 1) % 5]]))).collect()
}

/// The model a [`AgentKind::Model`] evaluation drives: loaded once per route (each job has its own), sampled with
/// `sampling` and a seed offset per repetition and route.
#[derive(Debug, Clone)]
pub struct ModelSpec {
    pub load: LoadOptions,
    pub sampling: SamplingOverrides,
}


#[derive(Debug, Clone)]
pub struct EvalConfig {
    pub agent: AgentKind,
    pub set: EvalSet,
    /// Only the first N routes of the set.
    pub routes: Option<usize>,
    /// Background traffic; `None`: the route's own ([`EpisodeConfig::evaluation`], scaled with the town).
    pub vehicles: Option<usize>,
    pub walkers: Option<usize>,
    pub noise: SensorNoise,
    pub route_targets: RouteTargets,
    /// Repetitions with sampling seeds seed, seed + 1, … (model only).
    pub reps: usize,
    /// Routes driven in parallel (model only; the privileged agents always use 2).
    pub jobs: usize,
    /// Infer every this many 20 Hz ticks, holding the control in between.
    pub infer_every: usize,
    /// The planner (and the oracle's controller) settings.
    pub planning: PlanningConfig,
    /// Subtracted from every desired speed (km/h), the paper's naïve baseline; recorded in the results.
    pub naive_kmh: f64,
    pub creep_after_s: f64,
    pub creep_reset_m: f64,
    /// Required for [`AgentKind::Model`].
    pub model: Option<ModelSpec>,
    /// Keep each finished route here and reuse it when a rerun has the same settings and weights, so that a long
    /// evaluation that is stopped goes on where it was. The key does not cover the code: clear the folder after
    /// changing the simulator or the model.
    pub route_dir: Option<std::path::PathBuf>,
    /// Drive only this share of the route runs ([`run_shard`]); `None`: all of them.
    pub shard: Option<Shard>,
}

/// What an evaluation produced.
pub struct EvalOutcome {
    /// The results JSON (aggregate, or mean ± std over repetitions, with the settings).
    pub results: serde_json::Value,
    /// Every route of every repetition.
    pub rows: Vec<RouteSummary>,
    /// Per route: the model's inference frames with their uncertainty.
    pub logs: Vec<Vec<UncertaintyRecord>>,
    /// The model's highest-variance frames over all routes.
    pub gallery: Vec<GalleryFrame>,
    pub routes: Vec<EvalRoute>,
    /// Where the weights came from (or what the privileged agent is).
    pub origin: String,
    pub agent: AgentKind,
}

type RouteOutput = (RouteSummary, (Vec<UncertaintyRecord>, [f64; 3], Vec<GalleryFrame>));

/// A finished route in [`EvalConfig::route_dir`], with the settings it was driven under.
#[derive(serde::Serialize, serde::Deserialize)]
struct StoredRoute {
    key: String,
    output: RouteOutput,
}

/// The CPU's model name: another CPU's kernels round differently, so a seed drives differently there.
fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo").ok().and_then(|s| s.lines().find(|l| l.starts_with("model name")).and_then(|l| l.split(':').nth(1)).map(|m| m.trim().to_string())).unwrap_or_else(|| std::env::consts::ARCH.to_string())
}

/// Every setting a route is driven with, and the weights file's length and content hash: what the routes of one
/// evaluation share, whichever job drove them. Not how many routes the run takes (route i is driven the same in a
/// run of the first 10 as in one of the whole set, so a short run can be extended), nor the share a shard drives.
fn settings_key(cfg: &EvalConfig) -> Result<String> {
    use std::hash::{Hash, Hasher};
    let weights = match cfg.model.as_ref().map(|m| &m.load.source) {
        Some(crate::model::WeightsSource::File(path)) => {
            let bytes = std::fs::read(path)?;
            let mut h = std::collections::hash_map::DefaultHasher::new();
            bytes.hash(&mut h);
            format!("{} bytes, hash {:016x}", bytes.len(), h.finish())
        }
        _ => String::new(),
    };
    let settings = EvalConfig { route_dir: None, routes: None, shard: None, ..cfg.clone() };
    Ok(format!("{} | {settings:?} | {weights}", env!("CARGO_PKG_VERSION")))
}

/// What a stored route must have been driven with to be reused: the settings and the CPU, whose kernels round
/// differently elsewhere.
fn route_key(cfg: &EvalConfig) -> Result<String> {
    Ok(format!("{} | {}", cpu_model(), settings_key(cfg)?))
}

fn load_route(path: &std::path::Path, key: &str) -> Option<RouteOutput> {
    let stored: StoredRoute = serde_json::from_slice(&std::fs::read(path).ok()?).ok()?;
    (stored.key == key).then_some(stored.output)
}

fn store_route(path: &std::path::Path, key: &str, output: &RouteOutput) -> Result<()> {
    // Written whole and renamed, so that a route cut off mid-write is driven again rather than misread.
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, serde_json::to_vec(&StoredRoute { key: key.to_string(), output: output.clone() })?)?;
    std::fs::rename(&tmp, path)?;
    Ok(())
}

/// One job's share of an evaluation, as in a Slurm job array: of the `reps × routes` route runs, shard `index` of
/// `count` drives those whose number is `index` modulo `count`. Written `K/N`, K from 0.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl Shard {
    pub const WHOLE: Shard = Shard { index: 0, count: 1 };

    fn owns(self, i: usize) -> bool {
        i % self.count == self.index
    }
}

impl std::str::FromStr for Shard {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let (k, n) = s.split_once('/').ok_or_else(|| format!("`{s}` is not K/N"))?;
        let (index, count) = (k.trim().parse::<usize>().map_err(|e| format!("K in `{s}`: {e}"))?, n.trim().parse::<usize>().map_err(|e| format!("N in `{s}`: {e}"))?);
        if count == 0 || index >= count {
            return Err(format!("`{s}`: need 0 <= K < N"));
        }
        Ok(Self { index, count })
    }
}

/// What one shard drove: its routes' outputs by run number, with everything a merge needs to check that the shards
/// belong to one evaluation and to write the same results JSON as an unsharded run.
#[derive(serde::Serialize, serde::Deserialize)]
pub struct ShardOutput {
    pub shard: Shard,
    /// [`settings_key`]: equal across the shards of one evaluation.
    settings: String,
    agent: AgentKind,
    set: EvalSet,
    routes: Option<usize>,
    reps: usize,
    origin: String,
    /// The settings' part of the results JSON.
    header: serde_json::Value,
    cpu: String,
    wall_s: f64,
    reused: usize,
    outputs: Vec<(usize, RouteOutput)>,
}

impl ShardOutput {
    /// How many route runs the shard drove (or reused).
    pub fn len(&self) -> usize {
        self.outputs.len()
    }

    pub fn is_empty(&self) -> bool {
        self.outputs.is_empty()
    }
}

/// Drive the set; seeded, so a rerun gives the same numbers.
pub fn run(cfg: &EvalConfig) -> Result<EvalOutcome> {
    merge(vec![run_shard(&EvalConfig { shard: None, ..cfg.clone() })?])
}

/// Drive this job's share of the set ([`EvalConfig::shard`], all of it when none); [`merge`] makes the results.
pub fn run_shard(cfg: &EvalConfig) -> Result<ShardOutput> {
    let t0 = std::time::Instant::now();
    let shard = cfg.shard.unwrap_or(Shard::WHOLE);
    let set: Vec<EvalRoute> = cfg.set.routes().into_iter().take(cfg.routes.unwrap_or(usize::MAX)).collect();
    let model_agent = cfg.agent == AgentKind::Model;
    let spec = match (cfg.agent, &cfg.model) {
        (AgentKind::Model, None) => anyhow::bail!("a model evaluation needs the model to drive"),
        (_, spec) => spec.clone(),
    };
    let reps = if model_agent { cfg.reps.max(1) } else { 1 };
    let planning = &cfg.planning;
    let origin = match cfg.agent {
        // A bad weights file stops here, before any route starts.
        AgentKind::Model => spec.as_ref().map(|s| s.load.load()).transpose()?.map(|m| m.1).unwrap_or_default(),
        AgentKind::Oracle => "lane-centre waypoints at the expert's target speed through the TF++ PID (privileged)".into(),
        AgentKind::Expert => "rule-based expert (privileged)".into(),
    };
    let n = set.len();
    let key = match &cfg.route_dir {
        Some(dir) => {
            std::fs::create_dir_all(dir)?;
            route_key(cfg)?
        }
        None => String::new(),
    };
    let mine: Vec<usize> = (0..n * reps).filter(|&i| shard.owns(i)).collect();
    let reused = std::sync::atomic::AtomicUsize::new(0);
    let results = parallel(mine.len(), if model_agent { cfg.jobs } else { 2 }, "routes", |j| -> Result<RouteOutput> {
        let i = mine[j];
        let stored = cfg.route_dir.as_ref().map(|d| d.join(format!("{}.json", route_name(&set, i))));
        if let Some(output) = stored.as_deref().and_then(|p| load_route(p, &key)) {
            reused.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            return Ok(output);
        }
        let output = drive_route(cfg, &spec, &set, i)?;
        if let Some(p) = &stored {
            store_route(p, &key, &output)?;
        }
        Ok(output)
    })?;
    let header = json!({
        "agent": cfg.agent,
        "weights": origin,
        "lambda": planning.lambda,
        "selection": planning.selection,
        "speed_from": planning.speed_source,
        "naive_kmh": cfg.naive_kmh,
        "brake_speed": planning.controller.brake_speed,
        "creep_after_s": cfg.creep_after_s,
        "creep_reset_m": cfg.creep_reset_m,
        "pinned_s": planning.creep.pinned_s,
        "back_off_s": planning.creep.back_off_s,
        "repetitions": reps,
        "routes": n,
        "set": cfg.set,
        "scenarios_per_route": set.iter().map(|s| s.2.iter().map(|k| format!("{k:?}")).collect::<Vec<_>>()).collect::<Vec<_>>(),
        "noise": cfg.noise,
        "route_targets": cfg.route_targets,
        "jobs": cfg.jobs,
        "infer_every": cfg.infer_every,
    });
    Ok(ShardOutput {
        shard,
        settings: settings_key(cfg)?,
        agent: cfg.agent,
        set: cfg.set,
        routes: cfg.routes,
        reps,
        origin,
        header,
        cpu: cpu_model(),
        wall_s: t0.elapsed().as_secs_f64(),
        reused: reused.into_inner(),
        outputs: mine.into_iter().zip(results).collect(),
    })
}

/// Why shards do not make one evaluation.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum MergeError {
    #[error("no shards to merge")]
    Empty,
    #[error("shard {0} was driven with other settings or weights than shard {1}")]
    Settings(String, String),
    #[error("shards of {0} and of {1} jobs do not belong to one evaluation")]
    Count(usize, usize),
    #[error("shard {0} is given twice")]
    Duplicate(String),
    #[error("shards {0:?} of {1} are missing")]
    Missing(Vec<usize>, usize),
    #[error("route run {0} is missing or driven twice")]
    Runs(usize),
}

fn shard_name(s: Shard) -> String {
    format!("{}/{}", s.index, s.count)
}

/// The results of an evaluation from all its shards: the same JSON, table and logs as one unsharded run gives,
/// except `wall_s` (the shards' sum), `routes_reused` (theirs summed) and `cpu` (each CPU that drove).
pub fn merge(mut shards: Vec<ShardOutput>) -> Result<EvalOutcome> {
    let first = shards.first().ok_or(MergeError::Empty)?;
    let (count, settings) = (first.shard.count, first.settings.clone());
    let mut seen = vec![false; count];
    for s in &shards {
        if s.shard.count != count {
            return Err(MergeError::Count(s.shard.count, count).into());
        }
        if s.settings != settings {
            return Err(MergeError::Settings(shard_name(s.shard), shard_name(first.shard)).into());
        }
        if std::mem::replace(&mut seen[s.shard.index], true) {
            return Err(MergeError::Duplicate(shard_name(s.shard)).into());
        }
    }
    let missing: Vec<usize> = (0..count).filter(|&k| !seen[k]).collect();
    if !missing.is_empty() {
        return Err(MergeError::Missing(missing, count).into());
    }
    shards.sort_by_key(|s| s.shard.index);
    let first = &shards[0];
    let (agent, eval_set, routes, reps, origin, header) = (first.agent, first.set, first.routes, first.reps, first.origin.clone(), first.header.clone());
    let set: Vec<EvalRoute> = eval_set.routes().into_iter().take(routes.unwrap_or(usize::MAX)).collect();
    let n = set.len();
    let wall_s: f64 = shards.iter().map(|s| s.wall_s).sum();
    let reused: usize = shards.iter().map(|s| s.reused).sum();
    let mut cpus: Vec<String> = shards.iter().map(|s| s.cpu.clone()).collect();
    cpus.dedup();
    let mut runs: Vec<(usize, RouteOutput)> = shards.into_iter().flat_map(|s| s.outputs).collect();
    runs.sort_by_key(|r| r.0);
    if let Some(bad) = (0..n * reps).find(|&i| runs.get(i).is_none_or(|r| r.0 != i)).or((runs.len() != n * reps).then_some(n * reps)) {
        return Err(MergeError::Runs(bad).into());
    }

    let (rows, extra): (Vec<RouteSummary>, Vec<(Vec<UncertaintyRecord>, [f64; 3], Vec<GalleryFrame>)>) = runs.into_iter().map(|r| r.1).unzip();
    let mut logs = vec![];
    let mut times = vec![];
    let mut gallery = vec![];
    for (l, t, g) in extra {
        logs.push(l);
        times.push(t);
        gallery.extend(g);
    }
    let frames: usize = logs.iter().map(Vec::len).sum();
    let ticks: f64 = rows.iter().map(|r| r.seconds / super::episode::DT).sum();
    let total = |k: usize| times.iter().map(|t| t[k]).sum::<f64>();
    let per_rep: Vec<serde_json::Value> = rows.chunks(n.max(1)).map(aggregate).collect();
    let mut res = if reps == 1 { per_rep[0].clone() } else { mean_std(&per_rep) };
    for (k, v) in header.as_object().into_iter().flatten().filter(|(k, _)| !matches!(k.as_str(), "jobs" | "infer_every")) {
        res[k] = v.clone();
    }
    res["wall_s"] = json!(wall_s);
    // Reused routes add no wall time, so a resumed evaluation's wall_s covers only the routes it drove.
    res["routes_reused"] = json!(reused);
    res["cpu"] = json!(cpus.join("; "));
    if agent == AgentKind::Model {
        // Where the time goes, per 20 Hz tick / per inference frame (summed over the parallel jobs).
        res["timing_ms"] = json!({"lidar_per_tick": 1e3 * total(0) / ticks.max(1.0), "camera_per_frame": 1e3 * total(1) / frames.max(1) as f64, "pipeline_per_frame": 1e3 * total(2) / frames.max(1) as f64, "jobs": header["jobs"], "infer_every": header["infer_every"]});
    }
    Ok(EvalOutcome { results: res, rows, logs, gallery, routes: set, origin, agent })
}

/// Route `i` of the repeated set (repetition `i / n`, route `i % n`): the name of its row and of its stored file.
fn route_name(set: &[EvalRoute], i: usize) -> String {
    let (town, route, _) = &set[i % set.len()];
    format!("town{town}_route{route}_rep{}", i / set.len())
}

/// Drive route `i` of the repeated set (repetition `i / n`, route `i % n`) with its own seeded sampling.
fn drive_route(cfg: &EvalConfig, spec: &Option<ModelSpec>, set: &[EvalRoute], i: usize) -> Result<RouteOutput> {
    let rep = i / set.len();
    let planning = &cfg.planning;
    let (town, route, kinds) = &set[i % set.len()];
    let base = EpisodeConfig::evaluation(*town, *route, kinds.clone());
    let ep_cfg = EpisodeConfig { vehicles: cfg.vehicles.unwrap_or(base.vehicles), walkers: cfg.walkers.unwrap_or(base.walkers), noise: cfg.noise, route_targets: cfg.route_targets, ..base };
    let mut ep = Episode::new(ep_cfg);
    let name = route_name(set, i);
    let none = |_: usize| Needs::default();
    match (cfg.agent, &spec) {
        (AgentKind::Model, Some(spec)) => {
            let (model, _) = spec.load.load()?;
            let mut sampling = spec.sampling.resolve(&model);
            sampling.seed = Some(spec.sampling.seed + rep as i64 * 1_000_003 + i as i64);
            let mut pl = planning.clone();
            pl.seed = planning.seed + (rep * 1000 + i) as u64;
            let pipe = Pipeline::new(model, sampling, Default::default(), pl)?;
            let mut agent = ModelAgent::new(pipe, cfg.infer_every, name.clone());
            drive(&mut ep, &mut agent as &mut dyn Agent, &none, &mut |_, _, _| Ok(()))?;
            Ok((ep.summary(name, agent.log.len()), (agent.log, [ep.lidar_s, ep.camera_s, agent.model_s], agent.gallery)))
        }
        // The privileged agents log no uncertainty, time no model and keep no gallery.
        _ => {
            let mut agent: Box<dyn Agent> = match cfg.agent {
                AgentKind::Oracle => Box::new(WaypointOracle::new(&ep, planning.controller.clone(), cfg.infer_every)),
                _ => Box::new(ExpertAgent::new(&ep)),
            };
            drive(&mut ep, agent.as_mut(), &none, &mut |_, _, _| Ok(()))?;
            Ok((ep.summary(name, 0), (vec![], [0.0; 3], vec![])))
        }
    }
}

impl EvalOutcome {
    /// The per-route table and the headline line (DS, RC, IS; mean ± std over repetitions).
    pub fn markdown(&self) -> String {
        let agent = self.agent;
        let res = &self.results;
        let reps = res["repetitions"].as_u64().unwrap_or(1);
        let f = |k: &str| if reps == 1 { format!("{:.2}", res[k].as_f64().unwrap_or(f64::NAN)) } else { format!("{:.2} ± {:.2}", res[k]["mean"].as_f64().unwrap_or(f64::NAN), res[k]["std"].as_f64().unwrap_or(f64::NAN)) };
        let name = serde_json::to_value(agent).ok().and_then(|v| v.as_str().map(String::from)).unwrap_or_default();
        let mut md = route_table(&self.rows);
        md += &format!("\n**{name} ({}): DS {}, RC {}, IS {}** over {} routes × {reps} repetitions\n", self.origin, f("driving_score"), f("route_completion"), f("infraction_score"), self.routes.len());
        md
    }

    /// Every inference frame's σ²_s with the ego position (CSV), and each town's map next to it
    /// (`<stem>_town<seed>.png` + `.json` with the pixel transform) for `tools/uncertainty_map.py`.
    pub fn write_uncertainty_log(&self, path: &std::path::Path) -> Result<()> {
        let mut w = String::from("route,t,x,y,speed,sigma2_s,sigma2_yaw,safety_brake,junction,interaction,situation,tp_x,tp_y,plan_end_x,plan_end_y,steer,desired_speed,creep,safety_box\n");
        for r in self.logs.iter().flatten() {
            let ([tx, ty], [ex, ey]) = (r.target_rep103, r.plan_end_rep103);
            w += &format!(
                "{},{:.2},{:.2},{:.2},{:.3},{:.5},{:.4},{},{},{},{},{tx:.2},{ty:.2},{ex:.2},{ey:.2},{:.3},{:.3},{},{}\n",
                r.route, r.t, r.x, r.y, r.speed, r.sigma2_s, r.sigma2_yaw, r.safety_brake, r.context.junction, r.context.interaction(), r.context.label(), r.steer, r.desired_speed, r.creep.name(), r.safety_box
            );
        }
        std::fs::write(path, w).with_context(|| format!("writing {}", path.display()))?;
        println!("wrote {} inference frames to {}", self.logs.iter().map(Vec::len).sum::<usize>(), path.display());
        let mut towns: Vec<u64> = self.routes.iter().map(|s| s.0).collect();
        towns.dedup();
        for t in towns {
            let town = Town::generate(TownConfig::evaluation(t));
            let routes: Vec<Vec<[f64; 2]>> = self.routes.iter().filter(|s| s.0 == t).map(|s| town.lane_route(&town.random_route(s.1, town.cfg.route_min_hops))).collect();
            let (img, meta) = pictures::town_map_with_transform(&town, &routes, 0.5);
            // Appended, not `with_extension`: a stem with a dot in it (`brake0.7_unc`) would lose its tail.
            let named = |ext: &str| path.with_file_name(format!("{}_town{t}.{ext}", path.file_stem().unwrap_or_default().to_string_lossy()));
            img.save(named("png"))?;
            std::fs::write(named("json"), serde_json::to_string(&meta)?)?;
        }
        Ok(())
    }

    /// The 12 highest-σ²_s frames (BEV, candidates, speeds, yaws) as JSON, for `tools/gallery.py`.
    pub fn write_gallery(&self, path: &std::path::Path) -> Result<()> {
        let mut gallery = self.gallery.clone();
        gallery.sort_by(|a, b| b.sigma2_s.total_cmp(&a.sigma2_s));
        gallery.truncate(12);
        std::fs::write(path, serde_json::to_string(&gallery)?).with_context(|| format!("writing {}", path.display()))?;
        println!("wrote the {} highest-variance frames to {}", gallery.len(), path.display());
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::episode::{planner_target, Control, Decision, Observation, STILL_SPEED};
    use std::collections::VecDeque;

    /// Every turning junction (heading change over 30°) of the evaluation routes with the target points placed as
    /// `placement`, walked 1 m at a time through TF++'s route planner up to the junction's entry: whether the target
    /// there is the turn's exit or a point past it (on the new road).
    fn targets_at_turn_entries(placement: RouteTargets) -> Vec<bool> {
        let heading = |r: &[[f64; 2]], i: usize| {
            let i = i.min(r.len() - 2);
            (r[i + 1][1] - r[i][1]).atan2(r[i + 1][0] - r[i][0])
        };
        let mut out = vec![];
        for (town, route, sc) in eval_set() {
            let ep = Episode::new(EpisodeConfig { vehicles: 0, walkers: 0, route_targets: placement, ..EpisodeConfig::evaluation(town, route, sc) });
            let r = &ep.world.ego_route.route;
            let mut planner: VecDeque<[f64; 2]> = ep.targets.iter().copied().collect();
            let mut walked = 0;
            for e in &ep.world.ego_route.entries {
                let mut tp = r[0];
                for p in &r[walked..=e.line] {
                    tp = planner_target(&mut planner, |w| *w, *p).unwrap();
                }
                walked = e.line + 1;
                let h0 = heading(r, e.line);
                let turn = (heading(r, e.exit) - h0 + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
                if turn.abs() < 30f64.to_radians() {
                    continue;
                }
                let nearest = (0..r.len()).min_by(|&a, &b| (r[a][0] - tp[0]).hypot(r[a][1] - tp[1]).total_cmp(&(r[b][0] - tp[0]).hypot(r[b][1] - tp[1]))).unwrap();
                out.push(nearest >= e.exit);
            }
        }
        out
    }

    #[test]
    fn a_rerun_reuses_stored_routes_only_when_the_settings_match() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = |vehicles: Option<usize>| EvalConfig {
            agent: AgentKind::Expert,
            set: EvalSet::Test,
            routes: Some(2),
            vehicles,
            walkers: None,
            noise: SensorNoise::default(),
            route_targets: RouteTargets::default(),
            reps: 1,
            jobs: 2,
            infer_every: 1,
            planning: PlanningConfig::default(),
            naive_kmh: 0.0,
            creep_after_s: 55.0,
            creep_reset_m: 0.0,
            model: None,
            route_dir: Some(dir.path().to_path_buf()),
            shard: None,
        };
        let rows = |o: &EvalOutcome| serde_json::to_string(&o.rows).unwrap();
        let fresh = run(&cfg(None)).unwrap();
        assert_eq!(fresh.results["routes_reused"], 0);
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 2);
        let again = run(&cfg(None)).unwrap();
        assert_eq!(again.results["routes_reused"], 2);
        assert_eq!(rows(&again), rows(&fresh));
        assert_eq!(again.results["driving_score"], fresh.results["driving_score"]);
        // Other settings drive the routes again (and replace what was stored).
        let other = run(&cfg(Some(0))).unwrap();
        assert_eq!(other.results["routes_reused"], 0);
        assert_ne!(rows(&other), rows(&fresh));
        // A route cut off mid-write is driven again, not misread.
        let first = std::fs::read_dir(dir.path()).unwrap().next().unwrap().unwrap().path();
        let bytes = std::fs::read(&first).unwrap();
        std::fs::write(&first, &bytes[..bytes.len() / 2]).unwrap();
        let partial = run(&cfg(Some(0))).unwrap();
        assert_eq!(partial.results["routes_reused"], 1);
        assert_eq!(rows(&partial), rows(&other));
        // Without a folder nothing is stored or reused.
        let plain = run(&EvalConfig { route_dir: None, ..cfg(None) }).unwrap();
        assert_eq!(plain.results["routes_reused"], 0);
        assert_eq!(rows(&plain), rows(&fresh));
        // A run of fewer or more routes reuses those it shares, driven as they were.
        let shorter = run(&EvalConfig { routes: Some(1), ..cfg(Some(0)) }).unwrap();
        assert_eq!(shorter.results["routes_reused"], 1);
        assert_eq!(serde_json::to_string(&shorter.rows[0]).unwrap(), serde_json::to_string(&other.rows[0]).unwrap());
        let longer = run(&EvalConfig { routes: Some(3), ..cfg(Some(0)) }).unwrap();
        assert_eq!(longer.results["routes_reused"], 2);
        assert_eq!(serde_json::to_string(&longer.rows[..2]).unwrap(), rows(&other));
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 3);
    }

    /// The results of an evaluation without the fields that say how it was run (the time, the reuse, the CPUs).
    fn scores(o: &EvalOutcome) -> serde_json::Value {
        let mut r = o.results.clone();
        for k in ["wall_s", "routes_reused", "cpu"] {
            r.as_object_mut().unwrap().remove(k);
        }
        r
    }

    #[test]
    fn shards_merge_into_the_unsharded_results() {
        let cfg = EvalConfig {
            agent: AgentKind::Oracle,
            set: EvalSet::Test,
            routes: Some(3),
            vehicles: None,
            walkers: None,
            noise: SensorNoise::default(),
            route_targets: RouteTargets::default(),
            reps: 1,
            jobs: 2,
            infer_every: 2,
            planning: PlanningConfig::default(),
            naive_kmh: 0.0,
            creep_after_s: 55.0,
            creep_reset_m: 0.0,
            model: None,
            route_dir: None,
            shard: None,
        };
        let whole = run(&cfg).unwrap();
        let shard = |k: usize, n: usize| run_shard(&EvalConfig { shard: Some(Shard { index: k, count: n }), ..cfg.clone() }).unwrap();
        // Two shards of 3 routes: routes 0 and 2, then route 1; given in either order.
        let (a, b) = (shard(0, 2), shard(1, 2));
        assert_eq!((a.len(), b.len()), (2, 1));
        let merged = merge(vec![b, a]).unwrap();
        assert_eq!(serde_json::to_string(&merged.rows).unwrap(), serde_json::to_string(&whole.rows).unwrap());
        assert_eq!(scores(&merged), scores(&whole));
        assert_eq!(merged.markdown(), whole.markdown());
        // One shard of one is the whole run.
        let alone = merge(vec![shard(0, 1)]).unwrap();
        assert_eq!(scores(&alone), scores(&whole));
        assert!(whole.results["driving_score"].as_f64().unwrap() > 0.0);
        // More shards than routes: the empty one merges as nothing.
        let four: Vec<ShardOutput> = (0..4).map(|k| shard(k, 4)).collect();
        assert!(four[3].is_empty());
        assert_eq!(scores(&merge(four).unwrap()), scores(&whole));

        // Shards that are not one evaluation are refused, naming the shard.
        let err = |v: Vec<ShardOutput>| merge(v).err().expect("refused").downcast::<MergeError>().unwrap();
        assert_eq!(err(vec![shard(0, 2)]), MergeError::Missing(vec![1], 2));
        assert_eq!(err(vec![shard(0, 2), shard(0, 2)]), MergeError::Duplicate("0/2".into()));
        assert_eq!(err(vec![shard(0, 2), shard(1, 3)]), MergeError::Count(3, 2));
        let other = run_shard(&EvalConfig { shard: Some(Shard { index: 1, count: 2 }), naive_kmh: 1.0, ..cfg.clone() }).unwrap();
        assert_eq!(err(vec![shard(0, 2), other]), MergeError::Settings("1/2".into(), "0/2".into()));
        assert_eq!(err(vec![]), MergeError::Empty);
        // A shard file that lost a route is refused too.
        let mut cut = shard(1, 2);
        cut.outputs.clear();
        assert_eq!(err(vec![shard(0, 2), cut]), MergeError::Runs(1));
        assert_eq!("3/4".parse::<Shard>(), Ok(Shard { index: 3, count: 4 }));
        for bad in ["4/4", "1", "a/2", "0/0"] {
            assert!(bad.parse::<Shard>().is_err(), "{bad}");
        }
    }

    #[test]
    fn junction_targets_show_a_turns_exit_from_its_entry() {
        let junctions = targets_at_turn_entries(RouteTargets::Junctions);
        let uniform = targets_at_turn_entries(RouteTargets::Uniform);
        assert_eq!(junctions.len(), uniform.len(), "the same routes and turns");
        assert!(junctions.len() >= 20, "{} turns", junctions.len());
        let short = |v: &[bool]| v.iter().filter(|past| !**past).count();
        eprintln!("{} turns; at the entry the target is before the exit on {} (uniform) / {} (junctions)", junctions.len(), short(&uniform), short(&junctions));
        // At the stop line the car is told where the turn ends, as in CARLA; the 30 m grid leaves some turns'
        // target inside the junction or still before it.
        assert_eq!(short(&junctions), 0);
        assert!(short(&uniform) > 0);
    }

    /// The car placed on each dense point of every evaluation route in turn: the command it is given there.
    /// With targets at the junctions it is the crossing's turn from the entry on (the target is then the exit), and
    /// LANEFOLLOW 10 m before the entry; the turns agree with the left-turn scenarios' own test of the junction
    /// geometry.
    #[test]
    fn the_command_is_the_turn_while_crossing_a_junction() {
        use crate::planning::RoadOption;
        let (mut turns, mut lefts) = (std::collections::HashMap::new(), 0);
        for (town, route, sc) in eval_set() {
            let mut ep = Episode::new(EpisodeConfig { vehicles: 0, walkers: 0, route_targets: RouteTargets::Junctions, ..EpisodeConfig::evaluation(town, route, sc) });
            let r = ep.world.ego_route.route.clone();
            let commands: Vec<RoadOption> = r
                .iter()
                .map(|p| {
                    (ep.world.ego.x, ep.world.ego.y) = (p[0], p[1]);
                    ep.observe(Default::default()).command
                })
                .collect();
            let entries = ep.world.ego_route.entries.clone();
            for (n, e) in entries.iter().enumerate() {
                assert_eq!(commands[e.line], e.turn, "town {town} route {route} entry {n}");
                let before = e.line.saturating_sub(10);
                if n == 0 || entries[n - 1].exit + 10 < before {
                    assert_eq!(commands[before], RoadOption::LaneFollow, "town {town} route {route} entry {n}");
                }
                *turns.entry(e.turn).or_insert(0) += 1;
            }
            for &(e, _, _) in &ep.world.ego_route.lefts {
                assert_eq!(entries[e].turn, RoadOption::Left);
                lefts += 1;
            }
        }
        eprintln!("turns {turns:?}, {lefts} unprotected lefts");
        for t in [RoadOption::Left, RoadOption::Right, RoadOption::Straight] {
            assert!(turns.get(&t).copied().unwrap_or(0) >= 5, "{t:?}: {turns:?}");
        }
        assert!(lefts > 0);
    }

    /// Drive every evaluation route with the agent `make` builds for it; the routes' summaries.
    fn drive_eval_set(make: impl Fn(&Episode) -> Box<dyn Agent>) -> Vec<RouteSummary> {
        drive_set(eval_set(), make)
    }

    fn drive_set(set: Vec<EvalRoute>, make: impl Fn(&Episode) -> Box<dyn Agent>) -> Vec<RouteSummary> {
        set.into_iter()
            .map(|(town, route, sc)| {
                let mut ep = Episode::new(EpisodeConfig::evaluation(town, route, sc));
                let mut agent = make(&ep);
                drive(&mut ep, agent.as_mut(), &|_| Needs::default(), &mut |_, _, _| Ok(())).unwrap();
                ep.summary(format!("{town}/{route}"), 0)
            })
            .collect()
    }

    #[test]
    fn the_expert_drives_the_evaluation_set_with_ds_at_least_90() {
        let rows = drive_eval_set(|ep| Box::new(ExpertAgent::new(ep)));
        let agg = aggregate(&rows);
        let ds = agg["driving_score"].as_f64().unwrap();
        assert!(ds >= 90.0, "expert DS {ds:.1}: {agg}");
        // Every scenario kind is on the evaluation set several times.
        for k in ScenarioKind::ALL {
            let n = rows.iter().filter(|r| r.scenarios.contains(&format!("{k:?}"))).count();
            assert!(n >= 4, "{k:?} placed on {n} routes");
        }
        // The LB 1.0 arithmetic: DS per route = RC · IS, IS = product of penalties.
        for r in &rows {
            let is = 0.5f64.powi(r.collisions_pedestrian as i32) * 0.6f64.powi(r.collisions_vehicle as i32) * 0.65f64.powi(r.collisions_static as i32) * 0.7f64.powi(r.red_lights as i32) * 0.8f64.powi(r.stop_signs as i32) * (1.0 - r.outside_lanes_percent / 100.0);
            assert!((r.infraction_score - is).abs() < 1e-12 && (r.driving_score - r.route_completion * is).abs() < 1e-9);
        }
    }

    /// The expert, but every time it would pull away from standing still it keeps braking for `hold` ticks more.
    struct LateStarter {
        expert: ExpertAgent,
        hold: usize,
        holding: usize,
        /// Held once already at this standstill.
        held: bool,
        restarts: usize,
    }

    impl Agent for LateStarter {
        fn needs(&self, _: usize) -> Needs {
            Needs::default()
        }
        fn act(&mut self, ep: &Episode, obs: &Observation) -> Result<Decision> {
            let mut d = self.expert.act(ep, obs)?;
            if ep.world.ego.v > STILL_SPEED {
                self.held = false;
            } else if !self.held && d.control.throttle > 0.0 {
                (self.holding, self.held) = (self.hold, true);
                self.restarts += 1;
            }
            if self.holding > 0 {
                self.holding -= 1;
                d.control = Control { brake: 1.0, ..Default::default() };
            }
            Ok(d)
        }
    }

    #[test]
    fn standing_time_is_free_only_where_the_expert_would_drive() {
        // The expert stands only for a reason; an agent that restarts 3 s late adds about 3 s of `free` standing per
        // restart (less where a new reason to wait turns up meanwhile: the light turns, a leader stops again).
        let set: Vec<_> = eval_set().into_iter().take(6).collect();
        let run = |late: Option<usize>| {
            let (mut free, mut total, mut restarts) = (0.0, 0.0, 0);
            for (town, route, sc) in &set {
                let mut ep = Episode::new(EpisodeConfig::evaluation(*town, *route, sc.clone()));
                let mut expert = ExpertAgent::new(&ep);
                let r = match late {
                    None => {
                        drive(&mut ep, &mut expert, &|_| Needs::default(), &mut |_, _, _| Ok(())).unwrap();
                        0
                    }
                    Some(hold) => {
                        let mut a = LateStarter { expert, hold, holding: 0, held: false, restarts: 0 };
                        drive(&mut ep, &mut a, &|_| Needs::default(), &mut |_, _, _| Ok(())).unwrap();
                        a.restarts
                    }
                };
                free += ep.standing.free;
                total += ep.standing.total();
                restarts += r;
            }
            (free, total, restarts)
        };
        let (free, total, _) = run(None);
        assert!(total > 20.0 && free < 0.02 * total, "expert stood {total:.1} s, {free:.1} s of it free");
        let (late_free, _, restarts) = run(Some(60));
        let added = late_free - free;
        assert!(restarts >= 6, "{restarts} restarts");
        assert!(added > 0.7 * 3.0 * restarts as f64 && added <= 3.0 * restarts as f64 + 1.0, "{added:.1} s free added over {restarts} late restarts");
    }

    #[test]
    fn the_expert_stands_only_where_the_context_names_a_reason() {
        // Where the expert waits, the uncertainty log's situation must say why (a leader, a light, a sign, a
        // pedestrian, a gap); a stand labelled `straight` would be a reason the labels miss.
        let (mut standing, mut unexplained) = (0usize, 0usize);
        let mut seen = std::collections::BTreeSet::new();
        for (town, route, sc) in eval_set().into_iter().take(6) {
            let mut ep = Episode::new(EpisodeConfig::evaluation(town, route, sc));
            let mut expert = ExpertAgent::new(&ep);
            drive(&mut ep, &mut expert, &|_| Needs::default(), &mut |ep, _, _| {
                if ep.world.ego.v <= STILL_SPEED && ep.world.time > 2.0 {
                    let label = ep.context().label();
                    standing += 1;
                    // Being in a junction is no reason to stand.
                    unexplained += usize::from(label.split('+').all(|p| p == "straight" || p == "junction"));
                    seen.extend(label.split('+').map(String::from));
                }
                Ok(())
            })
            .unwrap();
        }
        assert!(standing > 400, "{standing} standing ticks");
        assert!((unexplained as f64) < 0.02 * standing as f64, "{unexplained} of {standing} standing ticks with no reason");
        assert!(seen.contains("red_light") && seen.contains("leader"), "{seen:?}");
    }

    /// Distance from `p` to the route polyline.
    #[test]
    fn leaving_the_route_ends_it_with_a_route_deviation() {
        // The first evaluation route that is 40 m off its start heading 150 m in.
        let (town, route, sc) = eval_set().into_iter().find(|(t, r, sc)| {
            let ep = Episode::new(EpisodeConfig::evaluation(*t, *r, sc.clone()));
            let rt = &ep.world.ego_route.route;
            let (a, b, c) = (rt[0], rt[1], rt[150.min(rt.len() - 1)]);
            let heading = (b[1] - a[1]).atan2(b[0] - a[0]);
            let (dx, dy) = (c[0] - a[0], c[1] - a[1]);
            (-heading.sin() * dx + heading.cos() * dy).abs() > 40.0
        }).expect("a route that turns early");
        let mut ep = Episode::new(EpisodeConfig::evaluation(town, route, sc));
        // Nothing to run into (a collision would stop the car before it leaves the route).
        ep.world.town.boxes.clear();
        drive(&mut ep, &mut StraightOn, &|_| Needs::default(), &mut |_, _, _| Ok(())).unwrap();
        let r = ep.summary("straight on".into(), 0);
        assert!(r.route_deviation && !r.timeout, "{r:?}");
        assert!(r.route_completion < 50.0 && r.seconds < 60.0, "{r:?}");
        assert!(r.infractions.iter().any(|i| i.starts_with("RouteDeviation")), "{:?}", r.infractions);
    }

    #[test]
    fn the_long_set_is_longest6_like_and_the_expert_drives_it_with_ds_at_least_90() {
        let set = long_set();
        let (test_towns, dev_towns): (Vec<u64>, Vec<u64>) = (eval_set().iter().map(|r| r.0).collect(), dev_set().iter().map(|r| r.0).collect());
        assert!(set.iter().all(|r| r.0 >= 100 && !test_towns.contains(&r.0) && !dev_towns.contains(&r.0)), "held-out towns of its own");
        for k in ScenarioKind::ALL {
            let n: usize = set.iter().map(|r| r.2.iter().filter(|&&x| x == k).count()).sum();
            assert!((7..=8).contains(&n), "{k:?} asked for {n} times");
        }
        let rows = drive_set(set, |ep| Box::new(ExpertAgent::new(ep)));
        for r in &rows {
            assert!((1.0..=2.0).contains(&r.route_km), "{}: {:.2} km", r.name, r.route_km);
        }
        let agg = aggregate(&rows);
        let ds = agg["driving_score"].as_f64().unwrap();
        assert!(ds >= 90.0, "expert DS {ds:.1} on the long set: {agg}");
        assert!(rows.iter().all(|r| !r.blocked && !r.timeout), "{agg}");
    }

    #[test]
    fn perfect_waypoints_through_the_model_controller_drive_the_evaluation_set() {
        // The controller + vehicle half of the model agent, fed the route's lane centre at the expert's speed at
        // the model's 10 Hz: if this fails, closed-loop losses are not the planner's.
        let rows = drive_eval_set(|ep| Box::new(WaypointOracle::new(ep, Default::default(), 2)));
        let agg = aggregate(&rows);
        assert!(agg["driving_score"].as_f64().unwrap() >= 90.0, "{agg}");
        assert!(rows.iter().all(|r| r.outside_lanes_percent < 1.0 && !r.route_deviation && !r.blocked), "{agg}");
        // Lane-centre waypoints clip a parked car on one route, where the collision response pins the car until the
        // route times out; more than that is the controller's failure.
        assert!(rows.iter().filter(|r| r.timeout).count() <= 1, "{agg}");
    }

    /// Full throttle, wheel straight: leaves the route at its first turn.
    struct StraightOn;

    impl Agent for StraightOn {
        fn needs(&self, _: usize) -> Needs {
            Needs::default()
        }
        fn act(&mut self, _: &Episode, _: &Observation) -> Result<Decision> {
            Ok(Decision { control: Control { throttle: 0.5, ..Default::default() }, expert: None, perturbed: false })
        }
    }
}
