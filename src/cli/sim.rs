//! `endfuser sim ...`: towns, pictures, data collection, closed-loop evaluation and the ROS 2 world node.
use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use endfuser::sim::dataset::CameraShift;
use endfuser::sim::episode::{aggregate, dev_set, drive, eval_set, Agent, Episode, EpisodeConfig, ExpertAgent, Needs, RouteSummary, RouteTargets, SensorNoise};
use endfuser::sim::model_agent::{GalleryFrame, ModelAgent, UncertaintyRecord};
use endfuser::sim::oracle_agent::WaypointOracle;
use endfuser::sim::scenarios::ScenarioKind;
use endfuser::sim::{geometry::EgoPose, pictures, town::{Town, TownConfig}};
use rand::{Rng, SeedableRng};
use serde_json::json;
use std::path::{Path, PathBuf};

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
    /// Render no traffic-light heads (an ablation: the sensors as they were before the lamps; the lights still
    /// govern traffic and the expert).
    #[arg(long)]
    hide_light_heads: bool,
    /// Where the route's target points go: `uniform` (about every 30 m, wherever that falls; the shipped data and
    /// Table 1) or `junctions` (also at every junction's entry and exit, as the leaderboard's global plan keeps them).
    #[arg(long, default_value = "uniform")]
    route_targets: RouteTargets,
}

impl WorldArgs {
    fn noise(&self) -> SensorNoise {
        SensorNoise { lidar_range_m: self.lidar_noise, camera_levels: self.camera_noise, hide_light_heads: self.hide_light_heads }
    }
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
    Collect {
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
        /// Who drives: `expert`, or `model` (DAgger: the EnDfuser weights of --weights drive without the safety
        /// rule, and every saved frame is labelled by the expert's rollout from that state; implies
        /// --rollout-labels).
        #[arg(long, default_value = "expert")]
        policy: String,
        /// Label every saved frame with the expert's 2 s rollout from a copy of the world (`expert_waypoints`)
        /// instead of the driven future.
        #[arg(long)]
        rollout_labels: bool,
        /// `--policy model`: infer every this many 20 Hz ticks, holding the control in between.
        #[arg(long, default_value_t = 2)]
        infer_every: usize,
        #[command(flatten)]
        model: crate::ModelArgs,
        #[command(flatten)]
        world: WorldArgs,
    },
    /// Drive the standard evaluation routes (held-out towns) and write the results JSON + Markdown table.
    Eval(EvalArgs),
    /// PNG of a rendered sample at a route start: the camera image above the LiDAR BEV.
    Sample {
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value = "results/sample.png")]
        out: PathBuf,
    },
    /// Run the world as a ROS 2 node: publishes the carla-ros-bridge topics and /clock, consumes VehicleControl,
    /// and steps synchronously at 20 Hz (`sim drive --ros-args -p town_seed:=100 ...`).
    Drive {
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
    },
}

#[derive(Args)]
pub struct EvalArgs {
    /// `expert`, `model` (EnDfuser closed loop, in process) or `oracle` (perfect waypoints through the model's
    /// controller: how much of the model's score the controller loses).
    #[arg(long, default_value = "expert")]
    agent: String,
    #[arg(long, default_value = "results/eval_expert.json")]
    out: PathBuf,
    #[arg(long, default_value_t = EpisodeConfig::EVAL_VEHICLES)]
    vehicles: usize,
    #[arg(long, default_value_t = EpisodeConfig::EVAL_WALKERS)]
    walkers: usize,
    #[command(flatten)]
    model: crate::ModelArgs,
    #[command(flatten)]
    sampling: crate::SamplingArgs,
    /// The naïve baseline: subtract this many km/h from every desired speed (the paper's Fig. 4 uses 0.5 and 1).
    #[arg(long, default_value_t = 0.0)]
    naive_kmh: f64,
    /// The controller's stop threshold (m/s): full brake when the desired speed is below it. TF++'s 0.4 fits its
    /// speed classes, where a stop is exactly 0; the Algorithm 1 speed of a waypoint plan that stops is a few
    /// tenths of a m/s.
    #[arg(long, default_value_t = endfuser::planning::ControllerConfig::default().brake_speed)]
    brake_speed: f64,
    /// TF++'s creep override: after this many seconds standing still, 1 s at throttle ≥ 0.4 unless LiDAR points
    /// fill the box ahead (the leaderboard calls an agent blocked after 90 s); 0 = off.
    #[arg(long, default_value_t = 55.0)]
    creep_after_s: f64,
    /// Metres the car must cover before the creep's standstill clock restarts; 0 = TF++ (any frame above
    /// 0.1 m/s restarts it, so a crawl of a few cm at a time never creeps).
    #[arg(long, default_value_t = 0.0)]
    creep_reset_m: f64,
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
    /// `test`: the held-out evaluation routes (towns 100–103, the reported numbers); `dev`: the same recipe in towns
    /// 200–203, for choosing settings without looking at the test routes.
    #[arg(long, default_value = "test")]
    set: String,
    /// Log every inference frame's σ²_s with the ego position here (CSV); the towns' maps are written next to
    /// it (`<stem>_town<seed>.png` + `.json` with the pixel transform) for `launch_scripts/uncertainty_map.py`.
    #[arg(long)]
    uncertainty_log: Option<PathBuf>,
    /// Write the highest-σ²_s frames (BEV, candidates, speeds, yaws) here as JSON, for
    /// `launch_scripts/gallery.py`.
    #[arg(long)]
    gallery: Option<PathBuf>,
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

/// Run `work(i)` for i in 0..n on `jobs` threads with a progress bar; results in index order.
fn parallel<T: Send>(n: usize, jobs: usize, what: &str, work: impl Fn(usize) -> Result<T> + Sync) -> Result<Vec<T>> {
    let bar = indicatif::ProgressBar::new(n as u64);
    bar.set_style(indicatif::ProgressStyle::with_template(&format!("{{bar:40}} {{pos}}/{{len}} {what} {{elapsed_precise}} eta {{eta}} {{msg}}")).unwrap());
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results = std::sync::Mutex::new(vec![]);
    std::thread::scope(|sc| {
        for _ in 0..jobs.max(1) {
            sc.spawn(|| loop {
                let i = next.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                if i >= n {
                    break;
                }
                let r = work(i);
                bar.inc(1);
                results.lock().unwrap().push((i, r));
            });
        }
    });
    bar.finish();
    let mut rows = results.into_inner().unwrap();
    rows.sort_by_key(|r| r.0);
    rows.into_iter().map(|(_, r)| r).collect()
}

pub fn run(cmd: SimCmd) -> Result<()> {
    match cmd {
        SimCmd::Town { seed, routes, out } => {
            let town = Town::generate(TownConfig { seed, ..Default::default() });
            let rs: Vec<Vec<[f64; 2]>> = (0..routes as u64).map(|r| town.lane_route(&town.random_route(seed * 1000 + r, 3))).collect();
            save(pictures::town_map(&town, &rs, 0.5), &out)
        }
        SimCmd::Collect { out, routes, towns, seed, seconds, vehicles, walkers, scenarios, jobs, bag, no_shift_camera, shift_max_m, shift_max_deg, perturb, policy, rollout_labels, infer_every, model, world } => {
            use endfuser::sim::dataset::{collect_route_driven, CollectConfig};
            if towns > 100 {
                bail!("--towns {towns}: town seeds 100 and up are the held-out evaluation towns");
            }
            let model_drives = match policy.as_str() {
                "expert" => false,
                "model" => true,
                other => bail!("--policy {other}: expected `expert` or `model`"),
            };
            if model_drives && perturb {
                bail!("--perturb disturbs the expert; with --policy model the model drives");
            }
            if model_drives {
                crate::load_model(&model)?; // a bad weights file stops here, before any route starts
                if jobs > 1 && model.threads.is_none() {
                    tch::set_num_threads(1);
                }
            }
            let t0 = std::time::Instant::now();
            let results = parallel(routes, jobs, "routes", |i| {
                let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed * 100_000 + i as u64);
                let kinds: Vec<ScenarioKind> = (0..scenarios).map(|_| ScenarioKind::ALL[rng.gen_range(0..5)]).collect();
                let episode = EpisodeConfig {
                    town: TownConfig { seed: i as u64 % towns.max(1), ..Default::default() },
                    route_seed: seed * 100_000 + i as u64,
                    vehicles,
                    walkers,
                    max_seconds: seconds,
                    scenarios: kinds,
                    noise: world.noise(),
                    route_targets: world.route_targets,
                };
                let driver: Option<Box<dyn Agent>> = if model_drives {
                    let (m, _) = crate::load_model(&model)?;
                    // The policy as `sim eval --lambda none` drives it: the config's sampling, a random candidate and
                    // its own speed, seeded per route.
                    let args = crate::SamplingArgs { candidates: None, steps: None, eta: None, seed: seed as i64 * 1_000_003 + i as i64, lambda: "none".into(), selection: "random".into(), speed_from: "selected".into() };
                    let sampling = crate::sampling_config(&m, &args);
                    let planning = crate::planning_config(&args)?;
                    let pipe = endfuser::pipeline::Pipeline::new(m, sampling, Default::default(), planning)?;
                    Some(Box::new(ModelAgent::new(pipe, infer_every, format!("route{i}"))))
                } else {
                    None
                };
                let cfg = CollectConfig { out: out.clone(), episode, save_every: 5, bag, shift_camera: (!no_shift_camera).then_some(CameraShift { max_m: shift_max_m, max_deg: shift_max_deg }), perturb: perturb.then(Default::default), rollout_labels: rollout_labels || model_drives };
                collect_route_driven(&cfg, i, driver)
            })?;
            let frames: usize = results.iter().map(|r| r.frames).sum();
            let ds = results.iter().map(|r| r.driving_score).sum::<f64>() / results.len().max(1) as f64;
            let secs = t0.elapsed().as_secs_f64();
            println!("{} routes, {frames} saved frames in {secs:.1} s ({:.2} saved frames/s, {:.1} simulated ticks/s); {policy} mean DS {ds:.1}",
                results.len(), frames as f64 / secs, results.iter().map(|r| r.seconds / 0.05).sum::<f64>() / secs);
            std::fs::create_dir_all(&out)?;
            std::fs::write(out.join("collect_summary.json"), serde_json::to_string_pretty(&results)?)?;
            Ok(())
        }
        SimCmd::Eval(a) => eval(a),
        SimCmd::Sample { seed, out } => {
            let town = Town::generate(TownConfig { seed, ..Default::default() });
            let r = town.lane_route(&town.random_route(seed * 1000, 3));
            let (a, b) = (r[10], r[11]);
            let pose = EgoPose { x: a[0], y: a[1], yaw: (b[1] - a[1]).atan2(b[0] - a[0]) };
            save(pictures::sensor_sample(&town, &pose), &out)
        }
        SimCmd::Drive { args } => endfuser::ros::sim_node::run(args),
    }
}

/// Who drives `sim eval`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum EvalAgent {
    Expert,
    Model,
    Oracle,
}

fn eval(a: EvalArgs) -> Result<()> {
    let t0 = std::time::Instant::now();
    let set = match a.set.as_str() {
        "test" => eval_set(),
        "dev" => dev_set(),
        other => bail!("--set {other}: expected `test` or `dev`"),
    };
    let set: Vec<_> = set.into_iter().take(a.routes.unwrap_or(usize::MAX)).collect();
    let kind = match a.agent.as_str() {
        "expert" => EvalAgent::Expert,
        "model" => EvalAgent::Model,
        "oracle" => EvalAgent::Oracle,
        other => bail!("--agent {other}: expected `expert`, `model` or `oracle`"),
    };
    let model_agent = kind == EvalAgent::Model;
    let reps = if model_agent { a.reps.max(1) } else { 1 };
    let mut planning = crate::planning_config(&a.sampling)?;
    planning.naive_speed_reduction = a.naive_kmh / 3.6;
    planning.controller.brake_speed = a.brake_speed;
    planning.creep = endfuser::planning::CreepConfig { reset_m: a.creep_reset_m, ..endfuser::planning::CreepConfig::after(a.creep_after_s) };
    if model_agent && a.jobs > 1 && a.model.threads.is_none() {
        tch::set_num_threads(1);
    }
    let origin = match kind {
        EvalAgent::Model => crate::load_model(&a.model)?.1,
        EvalAgent::Oracle => "lane-centre waypoints at the expert's target speed through the TF++ PID (privileged)".into(),
        EvalAgent::Expert => "rule-based expert (privileged)".into(),
    };
    let n = set.len();
    let results = parallel(n * reps, if model_agent { a.jobs } else { 2 }, "routes", |i| -> Result<(RouteSummary, (Vec<UncertaintyRecord>, [f64; 3], Vec<GalleryFrame>))> {
        let (rep, (town, route, ref kinds)) = (i / n, set[i % n].clone());
        let cfg = EpisodeConfig { vehicles: a.vehicles, walkers: a.walkers, noise: a.world.noise(), route_targets: a.world.route_targets, ..EpisodeConfig::evaluation(town, route, kinds.clone()) };
        let mut ep = Episode::new(cfg);
        let name = format!("town{town}_route{route}_rep{rep}");
        let none = |_: usize| Needs::default();
        match kind {
            EvalAgent::Model => {
                let (model, _) = crate::load_model(&a.model)?;
                let mut sampling = crate::sampling_config(&model, &a.sampling);
                sampling.seed = Some(a.sampling.seed + rep as i64 * 1_000_003 + i as i64);
                let mut pl = planning.clone();
                pl.seed = planning.seed + (rep * 1000 + i) as u64;
                let pipe = endfuser::pipeline::Pipeline::new(model, sampling, Default::default(), pl)?;
                let mut agent = ModelAgent::new(pipe, a.infer_every, name.clone());
                drive(&mut ep, &mut agent as &mut dyn Agent, &none, &mut |_, _, _| Ok(()))?;
                Ok((ep.summary(name, agent.log.len()), (agent.log, [ep.lidar_s, ep.camera_s, agent.model_s], agent.gallery)))
            }
            // The privileged agents log no uncertainty, time no model and keep no gallery.
            EvalAgent::Oracle | EvalAgent::Expert => {
                let mut agent: Box<dyn Agent> = match kind {
                    EvalAgent::Oracle => Box::new(WaypointOracle::new(&ep, planning.controller.clone(), a.infer_every)),
                    _ => Box::new(ExpertAgent::new(&ep)),
                };
                drive(&mut ep, agent.as_mut(), &none, &mut |_, _, _| Ok(()))?;
                Ok((ep.summary(name, 0), (vec![], [0.0; 3], vec![])))
            }
        }
    })?;
    let (rows, extra): (Vec<RouteSummary>, Vec<(Vec<UncertaintyRecord>, [f64; 3], Vec<GalleryFrame>)>) = results.into_iter().unzip();
    let mut logs = vec![];
    let mut times = vec![];
    let mut gallery = vec![];
    for (l, t, g) in extra {
        logs.push(l);
        times.push(t);
        gallery.extend(g);
    }
    let frames: usize = logs.iter().map(Vec::len).sum();
    let ticks: f64 = rows.iter().map(|r| r.seconds / 0.05).sum();
    let total = |k: usize| times.iter().map(|t| t[k]).sum::<f64>();
    let per_rep: Vec<serde_json::Value> = rows.chunks(n).map(aggregate).collect();
    let mut res = if reps == 1 { per_rep[0].clone() } else { mean_std(&per_rep) };
    res["agent"] = json!(a.agent);
    res["weights"] = json!(origin);
    res["lambda"] = json!(planning.lambda);
    res["selection"] = json!(planning.selection);
    res["speed_from"] = json!(planning.speed_source);
    res["naive_kmh"] = json!(a.naive_kmh);
    res["brake_speed"] = json!(a.brake_speed);
    res["creep_after_s"] = json!(a.creep_after_s);
    res["creep_reset_m"] = json!(a.creep_reset_m);
    res["repetitions"] = json!(reps);
    res["routes"] = json!(n);
    res["set"] = json!(a.set);
    res["scenarios_per_route"] = json!(set.iter().map(|s| s.2.iter().map(|k| format!("{k:?}")).collect::<Vec<_>>()).collect::<Vec<_>>());
    res["noise"] = json!(a.world.noise());
    res["route_targets"] = json!(a.world.route_targets);
    res["wall_s"] = json!(t0.elapsed().as_secs_f64());
    if model_agent {
        // Where the time goes, per 20 Hz tick / per inference frame (summed over the parallel jobs).
        res["timing_ms"] = json!({"lidar_per_tick": 1e3 * total(0) / ticks.max(1.0), "camera_per_frame": 1e3 * total(1) / frames.max(1) as f64, "pipeline_per_frame": 1e3 * total(2) / frames.max(1) as f64, "jobs": a.jobs, "infer_every": a.infer_every});
        println!("timing: {}", res["timing_ms"]);
    }
    if let Some(d) = a.out.parent() {
        std::fs::create_dir_all(d)?;
    }
    std::fs::write(&a.out, serde_json::to_string_pretty(&res)?)?;
    let mut md = String::from("| route | RC | IS | DS | km | ped | veh | static | red | stop | outside lanes % | deviation | timeout | blocked | stood s (free) | scenarios |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n");
    for r in &rows {
        md += &format!("| {} | {:.1} | {:.3} | {:.1} | {:.2} | {} | {} | {} | {} | {} | {:.1} | {} | {} | {} | {:.0} ({:.0}) | {} |\n", r.name, r.route_completion, r.infraction_score, r.driving_score, r.km, r.collisions_pedestrian, r.collisions_vehicle, r.collisions_static, r.red_lights, r.stop_signs, r.outside_lanes_percent, r.route_deviation, r.timeout, r.blocked, r.standing_s.total(), r.standing_s.free, r.scenarios.join(", "));
    }
    let f = |k: &str| if reps == 1 { format!("{:.2}", res[k].as_f64().unwrap()) } else { format!("{:.2} ± {:.2}", res[k]["mean"].as_f64().unwrap(), res[k]["std"].as_f64().unwrap()) };
    md += &format!("\n**{} ({origin}): DS {}, RC {}, IS {}** over {n} routes × {reps} repetitions\n", a.agent, f("driving_score"), f("route_completion"), f("infraction_score"));
    std::fs::write(a.out.with_extension("md"), &md)?;
    print!("{md}");
    if let Some(path) = &a.uncertainty_log {
        let mut w = String::from("route,t,x,y,speed,sigma2_s,sigma2_yaw,safety_brake,junction,interaction,situation,tp_x,tp_y,plan_end_x,plan_end_y,steer\n");
        for r in logs.iter().flatten() {
            let ([tx, ty], [ex, ey]) = (r.target_rep103, r.plan_end_rep103);
            w += &format!(
                "{},{:.2},{:.2},{:.2},{:.3},{:.5},{:.4},{},{},{},{},{tx:.2},{ty:.2},{ex:.2},{ey:.2},{:.3}\n",
                r.route, r.t, r.x, r.y, r.speed, r.sigma2_s, r.sigma2_yaw, r.safety_brake, r.context.junction, r.context.interaction(), r.context.label(), r.steer
            );
        }
        std::fs::write(path, w).with_context(|| format!("writing {}", path.display()))?;
        println!("wrote {} inference frames to {}", logs.iter().map(Vec::len).sum::<usize>(), path.display());
        let mut towns: Vec<u64> = set.iter().map(|s| s.0).collect();
        towns.dedup();
        for t in towns {
            let town = Town::generate(TownConfig { seed: t, ..Default::default() });
            let routes: Vec<Vec<[f64; 2]>> = set.iter().filter(|s| s.0 == t).map(|s| town.lane_route(&town.random_route(s.1, 3))).collect();
            let (img, meta) = pictures::town_map_with_transform(&town, &routes, 0.5);
            // Appended, not `with_extension`: a stem with a dot in it (`brake0.7_unc`) would lose its tail.
            let named = |ext: &str| path.with_file_name(format!("{}_town{t}.{ext}", path.file_stem().unwrap().to_string_lossy()));
            img.save(named("png"))?;
            std::fs::write(named("json"), serde_json::to_string(&meta)?)?;
        }
    }
    if let Some(path) = &a.gallery {
        gallery.sort_by(|a, b| b.sigma2_s.total_cmp(&a.sigma2_s));
        gallery.truncate(12);
        std::fs::write(path, serde_json::to_string(&gallery)?).with_context(|| format!("writing {}", path.display()))?;
        println!("wrote the {} highest-variance frames to {}", gallery.len(), path.display());
    }
    println!("evaluation took {:.1} s; wrote {} and {}", t0.elapsed().as_secs_f64(), a.out.display(), a.out.with_extension("md").display());
    Ok(())
}

/// Mean and (sample) standard deviation across repetitions for every number in the aggregate (per-route detail
/// is kept per repetition).
fn mean_std(reps: &[serde_json::Value]) -> serde_json::Value {
    fn go(vals: &[&serde_json::Value]) -> serde_json::Value {
        match vals[0] {
            serde_json::Value::Number(_) => {
                let x: Vec<f64> = vals.iter().filter_map(|v| v.as_f64()).collect();
                let m = x.iter().sum::<f64>() / x.len() as f64;
                let sd = if x.len() > 1 { (x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (x.len() - 1) as f64).sqrt() } else { 0.0 };
                json!({"mean": m, "std": sd})
            }
            serde_json::Value::Object(o) => serde_json::Value::Object(o.keys().filter(|k| *k != "per_route").map(|k| (k.clone(), go(&vals.iter().map(|v| &v[k]).collect::<Vec<_>>()))).collect()),
            other => other.clone(),
        }
    }
    let mut out = go(&reps.iter().collect::<Vec<_>>());
    // CARLA-style top-level numbers stay plain numbers (the mean), with the spread alongside.
    for k in ["driving_score", "route_completion", "infraction_score"] {
        let (m, s) = (out[k]["mean"].clone(), out[k]["std"].clone());
        out[k] = m;
        out[format!("{k}_std")] = s;
    }
    out["per_repetition"] = json!(reps);
    out
}
