//! One closed-loop drive along a route: the world, the sensor rig, an agent that turns observations into control,
//! and the CARLA leaderboard 1.0 score of the result. Data collection, evaluation and `sim drive` all run through
//! [`drive`], so every agent is scored by the same code.
use super::dynamics::{ExpertControl, Situation};
use super::geometry::{Class, EgoPose};
use super::scenarios::{self, ScenarioKind};
use super::sensors::{Camera, Lidar};
use super::town::{Town, TownConfig};
use super::world::{Infraction, World};
use crate::planning::route_target;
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
    /// Render no traffic-light heads: the world as it was sensed before stop 14, when a light's state was in no
    /// sensor. For training-data ablations; driving and the expert are unchanged.
    pub hide_light_heads: bool,
}

/// Where a route's target points (the model's driving instruction) are placed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RouteTargets {
    /// About every 30 m along the route, wherever that falls (the shipped weights' data and Table 1).
    #[default]
    Uniform,
    /// Also at every junction's entry and exit, the 30 m count restarting there, as the leaderboard's global plan
    /// keeps the points where the road option changes: past the entry, a turn's target is its exit, to the side.
    Junctions,
}

impl std::str::FromStr for RouteTargets {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "uniform" => Ok(Self::Uniform),
            "junctions" => Ok(Self::Junctions),
            other => anyhow::bail!("route targets `{other}`: expected `uniform` or `junctions`"),
        }
    }
}

/// A route's target points: about `TARGET_SPACING_M` apart, and with [`RouteTargets::Junctions`] also at every
/// junction's entry and exit.
pub fn route_targets(route: &super::world::EgoRoute, placement: RouteTargets) -> Vec<[f64; 2]> {
    let keep: Vec<usize> = match placement {
        RouteTargets::Uniform => vec![],
        RouteTargets::Junctions => route.entries.iter().flat_map(|e| [e.line, e.exit]).collect(),
    };
    Town::target_points_keeping(&route.route, TARGET_SPACING_M, &keep)
}

/// The target points' spacing (the paper: "30 meters apart on average").
pub const TARGET_SPACING_M: f64 = 30.0;

/// TF++'s `RoutePlanner` on a route's remaining target points (`route_planner_min_distance` 7.5 m,
/// `route_planner_max_distance` 50 m): the target for a car at `ego` (world frame).
fn planner_target(planner: &mut VecDeque<[f64; 2]>, ego: [f64; 2]) -> Option<[f64; 2]> {
    route_target(planner, ego, 7.5, 50.0)
}

#[derive(Debug, Clone)]
pub struct EpisodeConfig {
    pub town: TownConfig,
    pub route_seed: u64,
    pub vehicles: usize,
    pub walkers: usize,
    /// Time limit; 0 = from the route length like the leaderboard's route timeout (length / 2 m/s + 30 s).
    pub max_seconds: f64,
    pub scenarios: Vec<ScenarioKind>,
    pub noise: SensorNoise,
    pub route_targets: RouteTargets,
}

impl EpisodeConfig {
    /// Background traffic of the evaluation and dev routes (and the defaults of `sim eval` and the world node).
    pub const EVAL_VEHICLES: usize = 12;
    pub const EVAL_WALKERS: usize = 6;

    /// An evaluation or dev route as `sim eval` drives it by default: the standard traffic, the leaderboard's
    /// route timeout, no sensor noise.
    pub fn evaluation(town: u64, route_seed: u64, scenarios: Vec<ScenarioKind>) -> Self {
        Self { town: TownConfig { seed: town, ..Default::default() }, route_seed, vehicles: Self::EVAL_VEHICLES, walkers: Self::EVAL_WALKERS, max_seconds: 0.0, scenarios, noise: SensorNoise::default(), route_targets: RouteTargets::Uniform }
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
}

#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct Control {
    pub throttle: f64,
    pub brake: f64,
    /// CARLA convention: positive steers right.
    pub steer: f64,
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
    planner: VecDeque<[f64; 2]>,
    rng: rand_chacha::ChaCha8Rng,
    /// The previous half sweep, world frame + intensity (so it can be moved into any later ego frame).
    prev_half: Vec<[f64; 4]>,
    pub tick: usize,
    pub km: f64,
    still_since: f64,
    pub blocked: bool,
    /// Seconds stood still, by what the expert would be waiting for.
    pub standing: StandingTime,
    /// Scenarios actually placed on the route.
    pub placed: Vec<ScenarioKind>,
    /// Wall time spent ray casting the LiDAR and the camera (s).
    pub lidar_s: f64,
    pub camera_s: f64,
}

/// CARLA's "agent blocked": no motion for this long.
const BLOCKED_S: f64 = 90.0;
/// At or below this speed (m/s) the ego counts as standing still.
const STILL_SPEED: f64 = 0.1;

/// Time stood still, split by the nearest reason the privileged expert has to wait (an obstacle within
/// [`StandingTime::NEAR_M`] of the bumper, or a pedestrian near the route). `free` is standing with none of them: a
/// stop the expert would not make, the time a closed-loop agent loses to a false stop or a missed restart.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct StandingTime {
    pub red_light: f64,
    pub vehicle: f64,
    pub stop_sign: f64,
    pub yield_gap: f64,
    pub hazard: f64,
    pub pedestrian: f64,
    pub free: f64,
}

impl StandingTime {
    pub const NEAR_M: f64 = 10.0;
    /// A leader slower than this (m/s) is one to wait behind.
    pub const LEADER_STILL: f64 = 1.0;
    /// A leader closer than this (m) is one to wait behind at any speed (the IDM's 4 m standstill gap + a car).
    pub const LEADER_CLOSE_M: f64 = 8.0;

    pub fn add(&mut self, sit: &Situation, dt: f64) {
        // A leader that is driving away is a reason to stand only while it is still close; beyond, the expert
        // accelerates behind it.
        let leader = sit.leader.filter(|l| l.1 < Self::LEADER_STILL || l.0 < Self::LEADER_CLOSE_M).map(|l| l.0);
        type Slot = fn(&mut StandingTime) -> &mut f64;
        let reasons: [(Option<f64>, Slot); 5] = [
            (sit.red_light_in, |s| &mut s.red_light),
            (leader, |s| &mut s.vehicle),
            (sit.stop_in, |s| &mut s.stop_sign),
            (sit.yield_in, |s| &mut s.yield_gap),
            (sit.hazard_in, |s| &mut s.hazard),
        ];
        let nearest = reasons.into_iter().filter_map(|(d, slot)| d.filter(|&d| d < Self::NEAR_M).map(|d| (d, slot))).min_by(|a, b| a.0.total_cmp(&b.0));
        let slot = match nearest {
            Some((_, slot)) => slot(self),
            None if sit.pedestrian_close => &mut self.pedestrian,
            None => &mut self.free,
        };
        *slot += dt;
    }

    pub fn total(&self) -> f64 {
        self.red_light + self.vehicle + self.stop_sign + self.yield_gap + self.hazard + self.pedestrian + self.free
    }

    fn sum(rows: &[RouteSummary]) -> StandingTime {
        rows.iter().fold(StandingTime::default(), |a, r| {
            let b = &r.standing_s;
            StandingTime {
                red_light: a.red_light + b.red_light,
                vehicle: a.vehicle + b.vehicle,
                stop_sign: a.stop_sign + b.stop_sign,
                yield_gap: a.yield_gap + b.yield_gap,
                hazard: a.hazard + b.hazard,
                pedestrian: a.pedestrian + b.pedestrian,
                free: a.free + b.free,
            }
        })
    }
}

impl Episode {
    pub fn new(mut cfg: EpisodeConfig) -> Self {
        let town = Town::generate(cfg.town.clone());
        let j = town.random_route(cfg.route_seed, 3);
        let mut world = World::new(town, cfg.vehicles, cfg.walkers, &j, cfg.route_seed ^ 0x5eed);
        world.light_heads_visible = !cfg.noise.hide_light_heads;
        let placed = scenarios::plan(&mut world, &cfg.scenarios);
        let targets = route_targets(&world.ego_route, cfg.route_targets);
        if cfg.max_seconds <= 0.0 {
            cfg.max_seconds = world.ego_route.length_m() / 2.0 + 30.0;
        }
        let lidar = Lidar { range_noise: cfg.noise.lidar_range_m, ..Default::default() };
        Self {
            planner: targets.iter().copied().collect(),
            targets,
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
            placed,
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
        let target_world = planner_target(&mut self.planner, ego).unwrap_or(*self.targets.last().unwrap());
        let target_next_world = self.planner.get(2).copied().unwrap_or(target_world);
        let mut obs = Observation { pose, speed: self.world.ego.v, target_world, target_next_world, ..Default::default() };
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
        self.km += self.world.ego.v * DT / 1000.0;
        if self.world.ego.v <= STILL_SPEED {
            self.standing.add(&self.world.ego_situation(), DT);
        }
        self.world.step(c.throttle, c.brake, c.steer, DT);
        if self.world.ego.v > STILL_SPEED {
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
        // Leaderboard 1.0: the product of the penalties, times the share of the covered route inside its lanes.
        let outside = er.criteria.outside_percent();
        let is: f64 = w.infractions.iter().map(|(_, k)| k.penalty()).product::<f64>() * (1.0 - outside / 100.0);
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
            scenarios: self.placed.iter().map(|k| format!("{k:?}")).collect(),
        }
    }
}

/// A red light's or a stop sign's line this close along the route (m) counts as one ahead in [`FrameContext`].
pub const RULE_AHEAD_M: f64 = 20.0;

#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct FrameContext {
    pub junction: bool,
    pub agents: Agents,
    pub red_light: bool,
    pub stop_sign: bool,
}

/// Which interactions with other agents a frame has (several can hold at once).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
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

#[derive(Debug, Clone, serde::Serialize)]
pub struct RouteSummary {
    pub name: String,
    pub town_seed: u64,
    pub route_seed: u64,
    pub frames: usize,
    pub route_completion: f64,
    pub infraction_score: f64,
    pub driving_score: f64,
    pub infractions: Vec<String>,
    pub seconds: f64,
    /// Distance the ego drove, km.
    pub km: f64,
    pub route_km: f64,
    pub timeout: bool,
    pub blocked: bool,
    /// The route ended in a route deviation (30 m from the route, or 30 % of it 15 m away).
    pub route_deviation: bool,
    /// Share of the covered route driven outside the route lanes (%); IS is multiplied by (1 − it / 100).
    pub outside_lanes_percent: f64,
    pub collisions_pedestrian: usize,
    pub collisions_vehicle: usize,
    pub collisions_static: usize,
    /// The static collisions by what was hit.
    pub static_hits: std::collections::BTreeMap<String, usize>,
    pub red_lights: usize,
    pub stop_signs: usize,
    /// Seconds stood still, by the reason the expert would have to wait (`free`: none).
    pub standing_s: StandingTime,
    pub scenarios: Vec<String>,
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

/// The privileged rule-based expert as an agent.
pub struct ExpertAgent {
    pub expert: super::dynamics::Expert,
}

impl ExpertAgent {
    pub fn new(ep: &Episode) -> Self {
        Self::taking_over(&ep.world)
    }

    /// The expert as it would drive from the world's current state: its only state is its route progress, which
    /// the world tracks with the same rule (`advance_progress` on the ego's position), so an expert made here at any
    /// tick of an expert drive is the one that drove it.
    pub fn taking_over(world: &World) -> Self {
        let er = &world.ego_route;
        let junctions = er.junctions.iter().map(|&n| world.town.nodes[n]).collect();
        let mut expert = super::dynamics::Expert::new(Default::default(), er.route.clone(), junctions);
        expert.progress = er.progress;
        Self { expert }
    }
}

/// What the expert would drive from here, for DAgger labels: the ego's world positions after every
/// `ticks_per_point` of `points × ticks_per_point` expert-driven ticks on a copy of the world, and whether that
/// drive stayed clean (no infraction and no route deviation). The agent's own drive continues untouched.
#[derive(Debug, Clone, PartialEq)]
pub struct ExpertRollout {
    pub positions: Vec<[f64; 2]>,
    pub clean: bool,
}

pub fn expert_rollout(world: &World, ticks_per_point: usize, points: usize) -> ExpertRollout {
    let mut w = world.clone();
    let mut expert = ExpertAgent::taking_over(world).expert;
    let infractions = w.infractions.len();
    let mut positions = Vec::with_capacity(points);
    for tick in 1..=ticks_per_point * points {
        let c = expert.step(&w.ego, &w.ego_situation());
        w.step(c.throttle, c.brake, c.steer, DT);
        if tick % ticks_per_point == 0 {
            positions.push([w.ego.x, w.ego.y]);
        }
    }
    let clean = w.infractions.len() == infractions && w.ego_route.criteria.deviated_at.is_none();
    ExpertRollout { positions, clean }
}

impl Agent for ExpertAgent {
    fn needs(&self, _: usize) -> Needs {
        Needs::default()
    }

    fn act(&mut self, ep: &Episode, _: &Observation) -> Result<Decision> {
        let sit = ep.world.ego_situation();
        let c = self.expert.step(&ep.world.ego, &sit);
        Ok(Decision { control: Control { throttle: c.throttle, brake: c.brake, steer: c.steer }, expert: Some((sit, c)), perturbed: false })
    }
}

/// The standard evaluation set: towns never used for training data (seeds 100–103), five fixed routes each, each
/// route with two of the five scenario kinds (every kind on eight routes).
pub fn eval_set() -> Vec<(u64, u64, Vec<ScenarioKind>)> {
    routes_in_towns(100)
}

/// The development set: the same recipe in four other unseen towns (seeds 200–203), for choosing settings without
/// looking at the evaluation routes.
pub fn dev_set() -> Vec<(u64, u64, Vec<ScenarioKind>)> {
    routes_in_towns(200)
}

fn routes_in_towns(first_town: u64) -> Vec<(u64, u64, Vec<ScenarioKind>)> {
    let k = ScenarioKind::ALL;
    (first_town..first_town + 4).flat_map(|t| (1..=5u64).map(move |r| (t, t * 1000 + r, vec![k[(r as usize - 1) % 5], k[(r as usize + 1) % 5]]))).collect()
}

/// Aggregate route summaries the CARLA leaderboard way: DS, RC and IS are means over routes; infractions per km.
pub fn aggregate(rows: &[RouteSummary]) -> serde_json::Value {
    let n = rows.len().max(1) as f64;
    let mean = |f: fn(&RouteSummary) -> f64| rows.iter().map(f).sum::<f64>() / n;
    let km: f64 = rows.iter().map(|r| r.km).sum::<f64>().max(1e-9);
    let per_km = |f: fn(&RouteSummary) -> usize| rows.iter().map(f).sum::<usize>() as f64 / km;
    serde_json::json!({
        "driving_score": mean(|r| r.driving_score),
        "route_completion": mean(|r| r.route_completion),
        "infraction_score": mean(|r| r.infraction_score),
        "km_driven": km,
        "outside_lanes_percent": mean(|r| r.outside_lanes_percent),
        "static_hits": rows.iter().flat_map(|r| r.static_hits.iter()).fold(serde_json::Map::new(), |mut m, (k, n)| {
            let total = m.get(k).and_then(|v| v.as_u64()).unwrap_or(0) + *n as u64;
            m.insert(k.clone(), total.into());
            m
        }),
        "per_km": {
            "collisions_pedestrian": per_km(|r| r.collisions_pedestrian),
            "collisions_vehicle": per_km(|r| r.collisions_vehicle),
            "collisions_static": per_km(|r| r.collisions_static),
            "red_light": per_km(|r| r.red_lights),
            "stop_sign": per_km(|r| r.stop_signs),
            "timeouts": per_km(|r| usize::from(r.timeout)),
            "route_deviations": per_km(|r| usize::from(r.route_deviation)),
            "blocked": per_km(|r| usize::from(r.blocked)),
        },
        // Where the route time went while standing: `free` is time lost to stops the expert would not make.
        "standing_s": StandingTime::sum(rows),
        "per_route": rows,
    })
}

/// The expert, steering hard right for 0.75 s every 4 s once moving (a DART-like burst), and reporting no expert
/// labels, as a model agent does: someone else's drive, for the DAgger tests.
#[cfg(test)]
pub(crate) struct Weaver(pub ExpertAgent);

#[cfg(test)]
impl Agent for Weaver {
    fn needs(&self, _: usize) -> Needs {
        Needs::default()
    }
    fn act(&mut self, ep: &Episode, obs: &Observation) -> Result<Decision> {
        let mut d = self.0.act(ep, obs)?;
        if ep.tick >= 60 && ep.tick % 80 < 15 {
            d.control.steer = 0.3;
        }
        d.expert = None;
        Ok(d)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
                    tp = planner_target(&mut planner, *p).unwrap();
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

    /// Drive every evaluation route with the agent `make` builds for it; the routes' summaries.
    fn drive_eval_set(make: impl Fn(&Episode) -> Box<dyn Agent>) -> Vec<RouteSummary> {
        eval_set()
            .into_iter()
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
                d.control = Control { throttle: 0.0, brake: 1.0, steer: 0.0 };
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
    fn off_route(route: &[[f64; 2]], p: [f64; 2]) -> f64 {
        route.windows(2).map(|w| super::super::town::seg_dist(p, w[0], w[1]).0).fold(f64::INFINITY, f64::min)
    }

    #[test]
    fn the_experts_rollout_is_its_own_future_and_brings_a_drifted_car_back() {
        let cfg = EpisodeConfig { max_seconds: 40.0, ..EpisodeConfig::evaluation(3, 3003, vec![ScenarioKind::ALL[0], ScenarioKind::ALL[2]]) };
        // 1. The expert drives: a rollout from a copy of the world at any tick is exactly what then happened.
        let mut ep = Episode::new(cfg.clone());
        let (mut rollouts, mut path) = (vec![], vec![]);
        let mut expert = ExpertAgent::new(&ep);
        drive(&mut ep, &mut expert, &|_| Needs::default(), &mut |ep, _, _| {
            if ep.tick % 5 == 0 {
                rollouts.push((ep.tick, expert_rollout(&ep.world, 5, 8)));
            }
            path.push([ep.world.ego.x, ep.world.ego.y]);
            Ok(())
        })
        .unwrap();
        path.push([ep.world.ego.x, ep.world.ego.y]);
        let mut compared = 0;
        for (t, r) in rollouts.iter().filter(|(t, _)| t + 40 < path.len()) {
            let future: Vec<[f64; 2]> = (1..=8).map(|k| path[t + 5 * k]).collect();
            assert_eq!(r.positions, future, "tick {t}");
            assert!(r.clean, "tick {t}: the expert's own drive has no infraction");
            compared += 1;
        }
        assert!(compared > 100, "{compared} rollouts compared");
        // 2. Someone else drives and knocks the car off its lane: the expert's rollout from there steers back.
        let mut ep = Episode::new(cfg);
        let mut drifted = vec![];
        let mut agent = Weaver(ExpertAgent::new(&ep));
        drive(&mut ep, &mut agent, &|_| Needs::default(), &mut |ep, _, _| {
            let route = &ep.world.ego_route.route;
            let off = off_route(route, [ep.world.ego.x, ep.world.ego.y]);
            if ep.tick % 5 == 0 && off > 0.7 && ep.world.ego.v > 3.0 {
                let r = expert_rollout(&ep.world, 5, 8);
                drifted.push((ep.tick, off, off_route(route, *r.positions.last().unwrap()), r.clean));
            }
            Ok(())
        })
        .unwrap();
        assert!(drifted.len() >= 5, "{} drifted frames", drifted.len());
        for (t, off, back, clean) in &drifted {
            assert!(*clean && *back < 0.5 * off, "tick {t}: {off:.2} m off the route, {back:.2} m after the expert's 2 s (clean: {clean})");
        }
    }

    /// Full throttle, wheel straight: leaves the route at its first turn.
    struct StraightOn;

    impl Agent for StraightOn {
        fn needs(&self, _: usize) -> Needs {
            Needs::default()
        }
        fn act(&mut self, _: &Episode, _: &Observation) -> Result<Decision> {
            Ok(Decision { control: Control { throttle: 0.5, brake: 0.0, steer: 0.0 }, expert: None, perturbed: false })
        }
    }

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
        drive(&mut ep, &mut StraightOn, &|_| Needs::default(), &mut |_, _, _| Ok(())).unwrap();
        let r = ep.summary("straight on".into(), 0);
        assert!(r.route_deviation && !r.timeout, "{r:?}");
        assert!(r.route_completion < 50.0 && r.seconds < 60.0, "{r:?}");
        assert!(r.infractions.iter().any(|i| i.starts_with("RouteDeviation")), "{:?}", r.infractions);
    }

    #[test]
    fn perfect_waypoints_through_the_model_controller_drive_the_evaluation_set() {
        // The controller + vehicle half of the model agent, fed the route's lane centre at the expert's speed at
        // the model's 10 Hz: if this fails, closed-loop losses are not the planner's.
        let rows = drive_eval_set(|ep| Box::new(super::super::oracle_agent::WaypointOracle::new(ep, Default::default(), 2)));
        let agg = aggregate(&rows);
        assert!(agg["driving_score"].as_f64().unwrap() >= 90.0, "{agg}");
        assert!(rows.iter().all(|r| r.outside_lanes_percent < 1.0 && !r.route_deviation && !r.blocked && !r.timeout), "{agg}");
    }
}
