//! One closed-loop drive along a route: the world, the sensor rig, an agent that turns observations into control,
//! and the CARLA leaderboard 1.0 score of the result. Data collection, evaluation and `sim drive` all run through
//! [`drive`], so every agent is scored by the same code.
use super::dynamics::{ExpertControl, Situation};
use super::geometry::{Class, EgoPose};
use super::scenarios::{self, ScenarioKind, Scenarios};
use super::scoring::{infraction_score, route_timeout_s, RouteSummary, StandingTime, BLOCKED_S, BLOCKED_SPEED};
use super::sensors::{Camera, Lidar};
use super::town::{Town, TownConfig};
use super::scoring::Infraction;
use super::world::World;
use crate::planning::{route_target, Commands, RoadOption};
use anyhow::Result;
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use std::collections::VecDeque;

pub const DT: f64 = 0.05;

/// Sensor noise and ablations (by default the world is noiseless and everything in it is sensed).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct SensorNoise {
    /// Std of Gaussian LiDAR range noise, m.
    pub lidar_range_m: f64,
    /// Std of Gaussian per-channel camera pixel noise, in 8-bit levels.
    pub camera_levels: f64,
    /// Render no traffic-light heads, so that a light's state is in no sensor: the world the shipped weights were
    /// trained in. For training-data ablations; driving and the expert are unchanged.
    pub hide_light_heads: bool,
}

/// Where a route's target points (the model's driving instruction) are placed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum RouteTargets {
    /// About every 30 m along the route, wherever that falls (the shipped weights' data and Table 1).
    #[default]
    Uniform,
    /// Also at every junction's entry and exit, the 30 m count restarting there, as the leaderboard's global plan
    /// keeps the points where the road option changes: past the entry, a turn's target is its exit, to the side.
    Junctions,
}


/// A route's target points: about `TARGET_SPACING_M` apart, and with [`RouteTargets::Junctions`] also at every
/// junction's entry and exit. Each has the road option of the dense route there, as in CARLA's global plan: a
/// junction's crossing (entry included, exit not) has the turn, everything else LANEFOLLOW.
pub fn route_targets(route: &super::world::EgoRoute, placement: RouteTargets) -> Vec<([f64; 2], RoadOption)> {
    let keep: Vec<usize> = match placement {
        RouteTargets::Uniform => vec![],
        RouteTargets::Junctions => route.entries.iter().flat_map(|e| [e.line, e.exit]).collect(),
    };
    let option = |k: usize| route.entries.iter().find(|e| e.line <= k && k < e.exit).map_or(RoadOption::LaneFollow, |e| e.turn);
    Town::target_indices_keeping(&route.route, TARGET_SPACING_M, &keep).into_iter().map(|k| (route.route[k], option(k))).collect()
}

/// The target points' spacing (the paper: "30 meters apart on average").
pub const TARGET_SPACING_M: f64 = 30.0;

/// TF++'s `RoutePlanner` on a route's remaining target points (`route_planner_min_distance` 7.5 m,
/// `route_planner_max_distance` 50 m): the target for a car at `ego` (world frame).
pub(crate) fn planner_target<T: Copy>(planner: &mut VecDeque<T>, xy: impl Fn(&T) -> [f64; 2], ego: [f64; 2]) -> Option<T> {
    route_target(planner, xy, ego, 7.5, 50.0)
}

#[derive(Debug, Clone)]
pub struct EpisodeConfig {
    pub town: TownConfig,
    pub route_seed: u64,
    pub vehicles: usize,
    pub walkers: usize,
    /// Time limit; 0 = the leaderboard's route timeout for the route's length ([`route_timeout_s`]).
    pub max_seconds: f64,
    pub scenarios: Vec<ScenarioKind>,
    pub noise: SensorNoise,
    pub route_targets: RouteTargets,
}

impl EpisodeConfig {
    /// Background traffic of the evaluation and dev routes in the standard town (and the defaults of the world
    /// node). Larger towns get it in proportion to their side, not their area: at the standard density per cell
    /// the world's traffic gridlocks in the long set's towns (the expert was blocked on 3 of 6 routes).
    pub const EVAL_VEHICLES: usize = 12;
    pub const EVAL_WALKERS: usize = 6;

    /// An evaluation route as `sim eval` drives it by default: its town ([`TownConfig::evaluation`]), the standard
    /// traffic density, the leaderboard's route timeout, no sensor noise.
    pub fn evaluation(town: u64, route_seed: u64, scenarios: Vec<ScenarioKind>) -> Self {
        let town = TownConfig::evaluation(town);
        let scale = (town.cells() as f64 / TownConfig::default().cells() as f64).sqrt();
        let (vehicles, walkers) = ((Self::EVAL_VEHICLES as f64 * scale).round() as usize, (Self::EVAL_WALKERS as f64 * scale).round() as usize);
        Self { town, route_seed, vehicles, walkers, max_seconds: 0.0, scenarios, noise: SensorNoise::default(), route_targets: RouteTargets::Uniform }
    }
}

/// What an agent (or a data writer) wants sensed this tick.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Needs {
    pub lidar: bool,
    pub camera: bool,
}

impl std::ops::BitOr for Needs {
    type Output = Needs;
    fn bitor(self, o: Needs) -> Needs {
        Needs { lidar: self.lidar || o.lidar, camera: self.camera || o.camera }
    }
}

/// This tick's sensor data. The LiDAR turns at 10 Hz, so a 20 Hz tick casts half a turn; `sweep` is that half plus
/// the previous one moved into the current sensor frame (REP-103 axes at the mount: x, y, z, intensity).
#[derive(Debug, Clone, Default)]
pub struct Observation {
    /// RGB8, `camera.width × camera.height × 3`.
    pub rgb: Option<Vec<u8>>,
    pub sweep: Option<Vec<[f32; 4]>>,
    pub pose: EgoPose,
    pub speed: f64,
    /// Target point (world frame), from the route with TF++'s route planner.
    pub target_world: [f64; 2],
    pub target_next_world: [f64; 2],
    /// TF++'s driving command and next command ([`Commands`]).
    pub command: RoadOption,
    pub next_command: RoadOption,
}

#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct Control {
    pub throttle: f64,
    pub brake: f64,
    /// CARLA convention: positive steers right.
    pub steer: f64,
    pub reverse: bool,
}

/// An agent's decision; the expert also says what it saw and aimed at (the dataset's labels).
#[derive(Debug, Clone, Default)]
pub struct Decision {
    pub control: Control,
    pub expert: Option<(Situation, ExpertControl)>,
    /// The control is not the agent's own (a DART recovery burst, `perturb.rs`).
    pub perturbed: bool,
}

pub trait Agent {
    fn needs(&self, tick: usize) -> Needs;
    fn act(&mut self, ep: &Episode, obs: &Observation) -> Result<Decision>;
}

pub struct Episode {
    pub cfg: EpisodeConfig,
    pub world: World,
    pub camera: Camera,
    pub lidar: Lidar,
    /// Target points about 30 m apart (the route as a leaderboard agent gets it), world frame.
    pub targets: Vec<[f64; 2]>,
    /// Each target point's road option.
    pub target_options: Vec<RoadOption>,
    /// Indices into `targets` not yet passed.
    planner: VecDeque<usize>,
    commands: Commands,
    rng: rand_chacha::ChaCha8Rng,
    /// The previous half sweep, world frame + intensity (so it can be moved into any later ego frame).
    prev_half: Vec<[f64; 4]>,
    pub tick: usize,
    pub km: f64,
    still_since: f64,
    pub blocked: bool,
    /// Seconds stood still, by what the expert would be waiting for.
    pub standing: StandingTime,
    /// The scenarios placed on the route, fired before each world step.
    pub scenarios: Scenarios,
    /// Wall time spent ray casting the LiDAR and the camera (s).
    pub lidar_s: f64,
    pub camera_s: f64,
}

/// At or below this speed (m/s) the ego counts as standing still.
pub(crate) const STILL_SPEED: f64 = 0.1;

impl Episode {
    pub fn new(mut cfg: EpisodeConfig) -> Self {
        let town = Town::generate(cfg.town.clone());
        let j = town.random_route(cfg.route_seed, cfg.town.route_min_hops);
        let mut world = World::new(town, cfg.vehicles, cfg.walkers, &j, cfg.route_seed ^ 0x5eed);
        world.light_heads_visible = !cfg.noise.hide_light_heads;
        let scenarios = scenarios::plan(&mut world, &cfg.scenarios);
        let (targets, target_options): (Vec<_>, Vec<_>) = route_targets(&world.ego_route, cfg.route_targets).into_iter().unzip();
        if cfg.max_seconds <= 0.0 {
            cfg.max_seconds = route_timeout_s(world.ego_route.length_m());
        }
        let lidar = Lidar { range_noise: cfg.noise.lidar_range_m, ..Default::default() };
        Self {
            planner: (0..target_options.len()).collect(),
            targets,
            target_options,
            commands: Commands::default(),
            rng: rand_chacha::ChaCha8Rng::seed_from_u64(cfg.route_seed),
            world,
            camera: Camera::default(),
            lidar,
            prev_half: vec![],
            tick: 0,
            km: 0.0,
            still_since: 0.0,
            blocked: false,
            standing: StandingTime::default(),
            scenarios,
            lidar_s: 0.0,
            camera_s: 0.0,
            cfg,
        }
    }

    pub fn pose(&self) -> EgoPose {
        EgoPose { x: self.world.ego.x, y: self.world.ego.y, yaw: self.world.ego.yaw }
    }

    pub fn finished(&self) -> bool {
        self.world.ego_route.done() || self.blocked || self.timed_out() || self.deviated()
    }

    /// The leaderboard's route deviation (`InRouteTest`), which ends the route.
    pub fn deviated(&self) -> bool {
        self.world.ego_route.criteria.deviated_at.is_some()
    }

    pub fn timed_out(&self) -> bool {
        !self.world.ego_route.done() && self.tick >= (self.cfg.max_seconds / DT).round() as usize
    }

    /// Sense what `needs` asks for. The LiDAR half sweep is cast every tick it is asked for; ask every tick for a
    /// consistent previous half.
    pub fn observe(&mut self, needs: Needs) -> Observation {
        let pose = self.pose();
        let ego = [pose.x, pose.y];
        let targets = &self.targets;
        let k = planner_target(&mut self.planner, |&i| targets[i], ego).unwrap_or(targets.len() - 1);
        let k_next = self.planner.get(2).copied().unwrap_or(k);
        let (target_world, target_next_world) = (targets[k], targets[k_next]);
        self.commands.update(target_world, self.target_options[k], self.target_options[k_next]);
        let mut obs = Observation {
            pose,
            speed: self.world.ego.v,
            target_world,
            target_next_world,
            command: self.commands.command(),
            next_command: self.commands.next_command(),
            ..Default::default()
        };
        if !(needs.lidar || needs.camera) {
            return obs;
        }
        let t0 = std::time::Instant::now();
        let scene = self.world.scene();
        if needs.lidar {
            let az0 = (self.tick % 2) as f64 * std::f64::consts::PI;
            let half = self.lidar.scan(&scene, &pose, az0, az0 + std::f64::consts::PI, &mut self.rng);
            let m = self.lidar.pos;
            let half_world: Vec<[f64; 4]> = half.iter().map(|p| {
                let w = pose.to_world([p[0] as f64 + m[0], p[1] as f64 + m[1], p[2] as f64 + m[2]]);
                [w.x, w.y, w.z, p[3] as f64]
            }).collect();
            let sweep = half.iter().copied().chain(self.prev_half.iter().map(|w| {
                let q = pose.to_ego(&nalgebra::Point3::new(w[0], w[1], w[2]));
                [(q[0] - m[0]) as f32, (q[1] - m[1]) as f32, (q[2] - m[2]) as f32, w[3] as f32]
            })).collect();
            obs.sweep = Some(sweep);
            self.prev_half = half_world;
        }
        let t1 = std::time::Instant::now();
        self.lidar_s += (t1 - t0).as_secs_f64();
        if needs.camera {
            let mut rgb = self.camera.render(&scene, &pose);
            add_camera_noise(&mut rgb, self.cfg.noise.camera_levels, &mut self.rng);
            obs.rgb = Some(rgb);
            self.camera_s += t1.elapsed().as_secs_f64();
        }
        obs
    }

    /// Apply the control for one 20 Hz tick.
    pub fn step(&mut self, c: Control) {
        if !self.world.ego.backward {
            self.km += self.world.ego.v * DT / 1000.0; // a back-off is no distance driven
        }
        if self.world.ego.v <= STILL_SPEED {
            self.standing.add(&self.world.ego_situation(), DT);
        }
        scenarios::fire(&mut self.world, &mut self.scenarios);
        self.world.step(c.throttle, c.brake, c.steer, c.reverse, DT);
        if self.world.ego.v >= BLOCKED_SPEED {
            self.still_since = self.world.time;
        } else if self.world.time - self.still_since > BLOCKED_S {
            self.blocked = true;
        }
        self.tick += 1;
    }

    /// Junction / interaction labels for the uncertainty analysis (privileged): in or near a junction box; an
    /// interaction with another agent (a leader within 15 m, a pedestrian near the route, a gap being judged, a
    /// forecast contact); and, apart from those, a red light or a stop sign ahead.
    pub fn context(&self) -> FrameContext {
        let sit = self.world.ego_situation();
        let near = |d: Option<f64>| d.is_some_and(|d| d < RULE_AHEAD_M);
        let agents = Agents { leader: sit.leader.is_some_and(|l| l.0 < 15.0), pedestrian: sit.pedestrian_close, yield_gap: sit.yield_in.is_some(), hazard: sit.hazard_in.is_some() };
        FrameContext { junction: self.world.ego_in_junction(8.0), agents, red_light: near(sit.red_light_in), stop_sign: near(sit.stop_in) }
    }

    pub fn summary(&self, name: String, frames: usize) -> RouteSummary {
        let w = &self.world;
        let er = &w.ego_route;
        let outside = er.criteria.outside_percent();
        let is = infraction_score(&w.infractions, outside);
        let mut infractions: Vec<String> = w.infractions.iter().map(|(t, k)| format!("{k:?} at {t:.1} s")).collect();
        if outside > 0.0 {
            infractions.push(format!("OutsideRouteLanes {outside:.1} % of {:.0} m", er.criteria.covered_m));
        }
        if let Some(t) = er.criteria.deviated_at {
            infractions.push(format!("RouteDeviation at {t:.1} s"));
        }
        let rc = er.completion();
        let count = |k: Infraction| w.infractions.iter().filter(|(_, x)| *x == k).count();
        RouteSummary {
            name,
            town_seed: self.cfg.town.seed,
            route_seed: self.cfg.route_seed,
            frames,
            route_completion: rc,
            infraction_score: is,
            driving_score: rc * is,
            infractions,
            seconds: w.time,
            km: self.km,
            route_km: er.length_m() / 1000.0,
            timeout: self.timed_out(),
            blocked: self.blocked,
            route_deviation: self.deviated(),
            outside_lanes_percent: outside,
            collisions_pedestrian: count(Infraction::CollisionPedestrian),
            collisions_vehicle: count(Infraction::CollisionVehicle),
            collisions_static: count(Infraction::CollisionStatic),
            static_hits: w.static_hits.iter().fold(std::collections::BTreeMap::new(), |mut m, c| {
                let name = match c {
                    Class::Vehicle => "parked_car",
                    Class::Building => "building",
                    Class::Pole => "pole",
                    Class::TrafficLight => "traffic_light",
                    Class::Pedestrian => "pedestrian",
                };
                *m.entry(name.to_string()).or_insert(0) += 1;
                m
            }),
            red_lights: count(Infraction::RedLight),
            stop_signs: count(Infraction::StopSign),
            standing_s: self.standing,
            scenarios: self.scenarios.placed().iter().map(|k| format!("{k:?}")).collect(),
        }
    }
}

/// A red light's or a stop sign's line this close along the route (m) counts as one ahead in [`FrameContext`].
pub const RULE_AHEAD_M: f64 = 20.0;

#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FrameContext {
    pub junction: bool,
    pub agents: Agents,
    pub red_light: bool,
    pub stop_sign: bool,
}

/// Which interactions with other agents a frame has (several can hold at once).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Agents {
    pub leader: bool,
    pub pedestrian: bool,
    pub yield_gap: bool,
    pub hazard: bool,
}

impl Agents {
    pub fn any(&self) -> bool {
        self.leader || self.pedestrian || self.yield_gap || self.hazard
    }
}

impl FrameContext {
    /// An interaction with another agent (the closed-loop σ²_s ratio's "interaction").
    pub fn interaction(&self) -> bool {
        self.agents.any()
    }

    /// The frame's situations joined by `+` (`leader+junction`), or `straight` when there is none.
    pub fn label(&self) -> String {
        let a = &self.agents;
        let parts: Vec<&str> = [(a.leader, "leader"), (a.pedestrian, "pedestrian"), (a.yield_gap, "yield"), (a.hazard, "hazard"), (self.red_light, "red_light"), (self.stop_sign, "stop_sign"), (self.junction, "junction")]
            .into_iter()
            .filter_map(|(on, name)| on.then_some(name))
            .collect();
        if parts.is_empty() { "straight".into() } else { parts.join("+") }
    }
}

/// Gaussian pixel noise of std `levels` (8-bit levels); nothing when `levels` is 0.
pub fn add_camera_noise(rgb: &mut [u8], levels: f64, rng: &mut impl rand::Rng) {
    if levels > 0.0 {
        let n = Normal::new(0.0, levels).unwrap();
        for px in rgb.iter_mut() {
            *px = (*px as f64 + n.sample(rng)).round().clamp(0.0, 255.0) as u8;
        }
    }
}

/// Drive until the route is done, the agent is blocked or time is up. `on_tick` sees every observation and
/// decision before the world moves (the dataset writer); `extra` adds what it needs sensed.
pub fn drive(ep: &mut Episode, agent: &mut dyn Agent, extra: &dyn Fn(usize) -> Needs, on_tick: &mut dyn FnMut(&Episode, &Observation, &Decision) -> Result<()>) -> Result<()> {
    while !ep.finished() {
        let obs = ep.observe(agent.needs(ep.tick) | extra(ep.tick));
        let d = agent.act(ep, &obs)?;
        on_tick(ep, &obs, &d)?;
        ep.step(d.control);
    }
    Ok(())
}
