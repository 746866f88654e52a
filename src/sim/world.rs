//! A running world: the town, traffic vehicles that follow their own routes with IDM, obey lights and stop signs
//! and give way inside junctions, pedestrians crossing the road, scripted adversarial scenarios, the ego on its
//! route, and the infractions the scoring needs (collisions, red lights, stop signs).
use super::scoring::{route_completion, CollisionTest, Contact, Infraction, LaneGeometry, RouteCriteria, StopSignTest};
use super::dynamics::{advance_progress, idm_accel, phase_group, Bicycle, LightCycle, LightState, Situation};
use super::geometry::{Box3, Class, Scene};
use super::town::{arc_lengths, JunctionControl, Town};
use crate::planning::RoadOption;
use rand::{Rng, SeedableRng};
use serde::Serialize;

pub const EGO_HALF: [f64; 3] = [2.45, 1.05, 0.8];
pub const CAR_HALF: [f64; 3] = [2.2, 0.95, 0.75];
pub const WALKER_HALF: [f64; 3] = [0.3, 0.3, 0.9];
/// A stopped car counts as having halted at a stop sign when its front is within this of the line (m).
const STOP_ZONE: f64 = 8.0;
/// Deceleration of a scripted hard brake (m/s²).
pub const HARD_BRAKE: f64 = 7.0;

/// Where a route enters a junction: the route index of the stop line, the first index past the junction box, the
/// junction, the approach link and what controls the approach.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Entry {
    pub line: usize,
    pub exit: usize,
    pub node: usize,
    pub link: usize,
    pub control: JunctionControl,
    /// The road option of the crossing, from the lane heading at the entry to the one at the exit.
    pub turn: RoadOption,
}

/// Entries of a dense route through the junction sequence `junctions` (the first junction is the start, so it has
/// none).
pub fn junction_entries(town: &Town, route: &[[f64; 2]], junctions: &[usize]) -> Vec<Entry> {
    let r = town.road_half_width() + 2.0 + 0.5;
    let mut out = vec![];
    let mut from = 0;
    for w in junctions.windows(2) {
        let Some(link) = town.link_between(w[0], w[1]) else { continue };
        let node = town.nodes[w[1]];
        let inside = |p: &[f64; 2]| (p[0] - node[0]).hypot(p[1] - node[1]) <= r;
        let Some(line) = (from..route.len()).find(|&i| inside(&route[i])) else { continue };
        let exit = (line..route.len()).find(|&i| !inside(&route[i])).unwrap_or(route.len() - 1);
        let heading = |i: usize| {
            let i = i.min(route.len() - 2);
            (route[i + 1][1] - route[i][1]).atan2(route[i + 1][0] - route[i][0])
        };
        let turn = RoadOption::of_turn(heading(line), heading(exit));
        out.push(Entry { line, exit, node: w[1], link, control: town.control(w[1], link), turn });
        from = exit;
    }
    out
}

/// What a scripted vehicle does beyond lane following.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Script {
    None,
    /// Stands still until the given time (a parked car about to pull out).
    HoldUntil(f64),
    /// Brakes at [`HARD_BRAKE`] from the given time until stopped, waits 2 s, then drives on.
    HardBrakeAt { at: f64, stopped_at: Option<f64> },
}

/// A traffic vehicle: a dense lane route and a position (arc index, fractional) along it.
#[derive(Debug, Clone)]
pub struct Vehicle {
    pub id: usize,
    pub route: Vec<[f64; 2]>,
    pub s: f64,
    pub v: f64,
    pub v0: f64,
    pub color: [u8; 3],
    pub entries: Vec<Entry>,
    /// Entries (indices) at whose stop sign this car has halted.
    stopped: Vec<usize>,
    /// Ignores lights, stop signs and right of way (scenario adversaries).
    pub reckless: bool,
    pub script: Script,
    /// Leaves the world at the end of its route instead of starting it again.
    pub despawn: bool,
}

impl Vehicle {
    pub fn new(id: usize, route: Vec<[f64; 2]>, entries: Vec<Entry>, s: f64, v: f64, v0: f64, color: [u8; 3]) -> Self {
        Self { id, route, s, v, v0, color, entries, stopped: vec![], reckless: false, script: Script::None, despawn: false }
    }

    pub fn pose(&self) -> ([f64; 2], f64) {
        pose_on(&self.route, self.s)
    }

    /// The entry whose junction box this car is inside, if any.
    fn inside(&self) -> Option<&Entry> {
        self.entries.iter().find(|e| e.line as f64 <= self.s + CAR_HALF[0] && self.s < e.exit as f64)
    }
}

pub fn pose_on(route: &[[f64; 2]], s: f64) -> ([f64; 2], f64) {
    let i = (s.floor().max(0.0) as usize).min(route.len() - 2);
    let f = (s - i as f64).clamp(0.0, 1.0);
    let (a, b) = (route[i], route[i + 1]);
    ([a[0] + (b[0] - a[0]) * f, a[1] + (b[1] - a[1]) * f], (b[1] - a[1]).atan2(b[0] - a[0]))
}

/// A pedestrian walking across a road between two sidewalk points.
#[derive(Debug, Clone)]
pub struct Walker {
    pub from: [f64; 2],
    pub to: [f64; 2],
    /// World time (s) since the walker was created.
    pub t: f64,
    pub speed: f64,
    /// Seconds to wait on the sidewalk before starting.
    pub delay: f64,
}

impl Walker {
    pub fn position(&self) -> [f64; 2] {
        self.position_in(0.0)
    }

    /// Where the walker will be `dt` seconds from now.
    pub fn position_in(&self, dt: f64) -> [f64; 2] {
        let len = (self.to[0] - self.from[0]).hypot(self.to[1] - self.from[1]);
        let f = ((self.t + dt - self.delay).max(0.0) * self.speed / len).clamp(0.0, 1.0);
        [self.from[0] + (self.to[0] - self.from[0]) * f, self.from[1] + (self.to[1] - self.from[1]) * f]
    }
}

/// The ego's route and how far along it the ego is.
#[derive(Debug, Clone)]
pub struct EgoRoute {
    pub junctions: Vec<usize>,
    /// Dense lane points, about 1 m apart.
    pub route: Vec<[f64; 2]>,
    pub entries: Vec<Entry>,
    /// Unprotected left turns: (entry index, unit approach direction, accepted gap in s). The gap is sampled per
    /// decision, so the same kind of situation is resolved both ways across the data.
    pub lefts: Vec<(usize, [f64; 2], f64)>,
    /// Index of the route point reached so far (the same measure scores route completion for every agent).
    pub progress: usize,
    /// Per entry: its stop line has been passed (and judged).
    passed: Vec<bool>,
    /// Per entry: the ego halted before its stop sign.
    halted: Vec<bool>,
    /// Cumulative length of `route` (m).
    cum: Vec<f64>,
    /// Outside-route-lanes and route-deviation bookkeeping.
    pub criteria: RouteCriteria,
}

impl EgoRoute {
    pub fn done(&self) -> bool {
        self.progress + 2 >= self.route.len()
    }

    /// Length of the dense route, metres.
    pub fn length_m(&self) -> f64 {
        self.cum.last().copied().unwrap_or(0.0)
    }

    /// Route completion, percent ([`route_completion`]).
    pub fn completion(&self) -> f64 {
        route_completion(&self.cum, self.progress, self.done())
    }

    /// Arc length (m) along the route at route index `i`.
    pub fn arc_at(&self, i: usize) -> f64 {
        self.cum[i.min(self.cum.len().saturating_sub(1))]
    }
}

/// `Clone` so that a privileged look-ahead (the expert's rollout for DAgger labels, `episode::expert_rollout`) can
/// run on a copy: `step` draws no random numbers, so a copy evolves exactly as the original would.
#[derive(Clone)]
pub struct World {
    pub town: Town,
    pub lights: LightCycle,
    /// Per-junction phase offsets (s).
    pub light_offset: Vec<f64>,
    pub vehicles: Vec<Vehicle>,
    pub walkers: Vec<Walker>,
    pub ego: Bicycle,
    pub ego_route: EgoRoute,
    pub time: f64,
    pub infractions: Vec<(f64, Infraction)>,
    /// What each counted static collision hit (parked car, building, pole, light), in order.
    pub static_hits: Vec<Class>,
    collisions: CollisionTest,
    stop_signs: StopSignTest,
    next_id: usize,
    /// Whether the sensors see the traffic-light heads (true unless an ablation hides them; they are no collision
    /// boxes either way).
    pub light_heads_visible: bool,
}

/// The lit lamp of a light head.
pub fn lamp_color(state: LightState) -> [u8; 3] {
    match state {
        LightState::Red => [235, 25, 25],
        LightState::Yellow => [245, 200, 20],
        LightState::Green => [30, 225, 70],
    }
}

/// Oriented-rectangle overlap in the plane (separating axis test).
pub fn boxes_overlap(a: ([f64; 2], f64, [f64; 2]), b: ([f64; 2], f64, [f64; 2])) -> bool {
    let axes = |yaw: f64| {
        let (s, c) = yaw.sin_cos();
        [[c, s], [-s, c]]
    };
    let corners = |(p, yaw, h): ([f64; 2], f64, [f64; 2])| {
        let [u, v] = axes(yaw);
        [(1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)].map(|(i, j)| [p[0] + u[0] * h[0] * i + v[0] * h[1] * j, p[1] + u[1] * h[0] * i + v[1] * h[1] * j])
    };
    let (ca, cb) = (corners(a), corners(b));
    for ax in axes(a.1).into_iter().chain(axes(b.1)) {
        let proj = |c: &[[f64; 2]; 4]| c.iter().map(|p| p[0] * ax[0] + p[1] * ax[1]).fold((f64::MAX, f64::MIN), |(lo, hi), x| (lo.min(x), hi.max(x)));
        let ((a0, a1), (b0, b1)) = (proj(&ca), proj(&cb));
        if a1 < b0 || b1 < a0 {
            return false;
        }
    }
    true
}

fn min_gap(a: Option<(f64, f64)>, b: Option<(f64, f64)>) -> Option<(f64, f64)> {
    match (a, b) {
        (Some(x), Some(y)) => Some(if x.0 <= y.0 { x } else { y }),
        (x, y) => x.or(y),
    }
}

impl World {
    /// A world with `n_vehicles` traffic cars and `n_walkers` pedestrians (seeded) and the ego at rest at the start
    /// of the lane route through `junctions`.
    pub fn new(town: Town, n_vehicles: usize, n_walkers: usize, junctions: &[usize], seed: u64) -> Self {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let light_offset = (0..town.nodes.len()).map(|_| rng.gen_range(0.0..32.0)).collect();
        let route = town.lane_route(junctions);
        let entries = junction_entries(&town, &route, junctions);
        let lefts = Self::left_turns(&town, junctions, &entries).into_iter().map(|(e, d)| (e, d, rng.gen_range(2.0..7.0))).collect();
        let yaw = (route[1][1] - route[0][1]).atan2(route[1][0] - route[0][0]);
        let ego = Bicycle { x: route[0][0], y: route[0][1], yaw, v: 0.0, backward: false };
        let n_entries = entries.len();
        let cum = arc_lengths(&route);
        let ego_route = EgoRoute { junctions: junctions.to_vec(), route, entries, lefts, progress: 0, passed: vec![false; n_entries], halted: vec![false; n_entries], cum, criteria: RouteCriteria::default() };
        let mut w = Self { town, lights: LightCycle::default(), light_offset, vehicles: vec![], walkers: vec![], ego, ego_route, time: 0.0, infractions: vec![], static_hits: vec![], collisions: CollisionTest::default(), stop_signs: StopSignTest::default(), next_id: 1, light_heads_visible: true };
        for k in 0..n_vehicles {
            let j = w.town.random_route(seed.wrapping_mul(7919).wrapping_add(k as u64), 3);
            let route = w.town.lane_route(&j);
            let s = rng.gen_range(0.0..(route.len() as f64 * 0.5));
            let (p, _) = pose_on(&route, s);
            if (p[0] - ego.x).hypot(p[1] - ego.y) < 15.0 {
                continue; // do not spawn on top of the ego
            }
            let color = [[180, 30, 30], [30, 80, 180], [200, 200, 200], [40, 40, 40], [220, 180, 40]][k % 5];
            let entries = junction_entries(&w.town, &route, &j);
            let v0 = rng.gen_range(6.0..9.0);
            w.add_vehicle(Vehicle::new(0, route, entries, s, 0.0, v0, color));
        }
        for _ in 0..n_walkers {
            let k = rng.gen_range(0..w.town.links.len());
            let road = &w.town.roads[k];
            let s = rng.gen_range(25.0..(road.len() - 25.0).max(26.0));
            let (c, d) = road.at(s);
            let side = w.town.road_half_width() + 1.0;
            let (from, to) = ([c[0] - d[1] * side, c[1] + d[0] * side], [c[0] + d[1] * side, c[1] - d[0] * side]);
            w.walkers.push(Walker { from, to, t: 0.0, speed: rng.gen_range(1.0..1.6), delay: rng.gen_range(0.0..20.0) });
        }
        w
    }

    /// Adds a vehicle with a fresh id; returns the id.
    pub fn add_vehicle(&mut self, mut v: Vehicle) -> usize {
        v.id = self.next_id;
        self.next_id += 1;
        self.vehicles.push(v);
        self.next_id - 1
    }

    /// Unprotected left turns among a route's entries: (entry index, unit approach direction). Left = the exit
    /// turns counter-clockwise from the approach by more than 30°, at a signalised junction.
    fn left_turns(town: &Town, junctions: &[usize], entries: &[Entry]) -> Vec<(usize, [f64; 2])> {
        let unit = |a: [f64; 2], b: [f64; 2]| {
            let l = (b[0] - a[0]).hypot(b[1] - a[1]);
            [(b[0] - a[0]) / l, (b[1] - a[1]) / l]
        };
        junctions
            .windows(3)
            .filter_map(|w| {
                let (a, n, b) = (town.nodes[w[0]], town.nodes[w[1]], town.nodes[w[2]]);
                let (din, dout) = (unit(a, n), unit(n, b));
                let cross = din[0] * dout[1] - din[1] * dout[0];
                let e = entries.iter().position(|e| e.node == w[1] && e.control == JunctionControl::Light)?;
                (cross > 0.5).then_some((e, din))
            })
            .collect()
    }

    /// The ego's light-controlled entries as (stop-line index, junction, link), for labels.
    pub fn ego_lights(&self) -> impl Iterator<Item = &Entry> {
        self.ego_route.entries.iter().filter(|e| e.control == JunctionControl::Light)
    }

    pub fn light(&self, node: usize, link: usize) -> LightState {
        self.lights.state(self.time, phase_group(&self.town, link), self.light_offset[node])
    }

    /// Is any vehicle other than `me` (or the ego) inside junction `node`, having come from another approach?
    fn junction_busy(&self, node: usize, link: usize, me: Option<usize>) -> bool {
        let others = self.vehicles.iter().filter(|v| Some(v.id) != me).filter_map(|v| v.inside()).any(|e| e.node == node && e.link != link);
        let ego = &self.ego_route;
        let ego_in = ego.entries.iter().any(|e| e.node == node && e.link != link && e.line <= ego.progress + 3 && ego.progress < e.exit);
        others || (me.is_some() && ego_in)
    }

    /// Does another car approaching junction `node` from another link have priority over `me` (`to_line` m from
    /// my line)? First come, first served: the one nearer its line goes first, ties by id, so no two cars wait for
    /// each other.
    fn yields_to_approaching(&self, node: usize, link: usize, me: usize, to_line: f64) -> bool {
        self.vehicles.iter().filter(|o| o.id != me).any(|o| {
            o.entries.iter().find(|e| e.line as f64 - o.s - CAR_HALF[0] >= -0.5).is_some_and(|e| {
                let d = e.line as f64 - o.s - CAR_HALF[0];
                e.node == node && e.link != link && d < 8.0 && (d < to_line - 0.5 || ((d - to_line).abs() <= 0.5 && o.id < me))
            })
        })
    }

    /// The nearest thing a traffic car must stop for: red light, stop sign, a busy junction, or its leader.
    fn vehicle_obstacle(&self, idx: usize) -> Option<(f64, f64)> {
        let me = &self.vehicles[idx];
        let mut obstacle = None;
        if !me.reckless {
            if let Some((ei, e)) = me.entries.iter().enumerate().find(|(_, e)| e.line as f64 - me.s - CAR_HALF[0] >= -0.5) {
                let to_line = e.line as f64 - me.s - CAR_HALF[0];
                let must_stop = match e.control {
                    JunctionControl::Light => self.light(e.node, e.link) != LightState::Green,
                    JunctionControl::Stop => !me.stopped.contains(&ei),
                    JunctionControl::None => false,
                } || (to_line < 8.0 && (self.junction_busy(e.node, e.link, Some(me.id)) || self.yields_to_approaching(e.node, e.link, me.id, to_line)));
                if must_stop {
                    obstacle = Some((to_line.max(0.1), 0.0));
                }
            }
        }
        // Leader: another car going my way (or the ego, whichever way) within 2 m of my route ahead, up to 50 m.
        // Cars crossing my path are a matter for the junction rules above, not car following: treating them as
        // leaders would gridlock two cars that each wait for the other.
        let ahead = |p: [f64; 2], yaw: Option<f64>| -> Option<f64> {
            let i0 = me.s.floor().max(0.0) as usize;
            (i0..(i0 + 50).min(me.route.len() - 1)).find(|&i| {
                let (a, b) = (me.route[i], me.route[i + 1]);
                let along = yaw.is_none_or(|y| ((b[0] - a[0]) * y.cos() + (b[1] - a[1]) * y.sin()) / (b[0] - a[0]).hypot(b[1] - a[1]).max(1e-9) > 0.5);
                along && (a[0] - p[0]).hypot(a[1] - p[1]) < 2.0
            }).map(|i| i as f64 - me.s)
        };
        let others = self.vehicles.iter().filter(|o| o.id != me.id).map(|o| {
            let (p, yaw) = o.pose();
            (p, Some(yaw), o.v)
        }).chain(std::iter::once(([self.ego.x, self.ego.y], None, self.ego.v)));
        for (p, yaw, v) in others {
            if let Some(d) = ahead(p, yaw) {
                let gap = d - 2.0 * CAR_HALF[0];
                if gap > -1.0 {
                    obstacle = min_gap(obstacle, Some((gap.max(0.1), v)));
                }
            }
        }
        obstacle
    }

    /// What the ego's expert sees along its route (privileged information).
    pub fn ego_situation(&self) -> Situation {
        let er = &self.ego_route;
        let (route, progress) = (&er.route, er.progress);
        let ahead_of = |e: &Entry| e.line + 1 >= progress;
        let to_line = |e: &Entry| e.line as f64 - progress as f64 - EGO_HALF[0];
        let red_light_in = er.entries.iter().filter(|e| ahead_of(e) && e.control == JunctionControl::Light).find(|e| self.light(e.node, e.link) != LightState::Green).map(to_line);
        // Stop signs: a standing obstacle at the line until the ego has halted there; then wait while the junction
        // is busy with cars from other approaches.
        let stop_in = er.entries.iter().enumerate().filter(|(_, e)| ahead_of(e) && e.control == JunctionControl::Stop).find(|(i, e)| {
            !er.halted[*i] || (to_line(e) < STOP_ZONE && progress < e.line && self.junction_busy(e.node, e.link, None))
        }).map(|(_, e)| to_line(e).max(0.1));
        let end = (progress + 40).min(route.len());
        let on_route = |p: [f64; 2], w: f64| (progress..end).find(|&i| (route[i][0] - p[0]).hypot(route[i][1] - p[1]) < w).map(|i| (i - progress) as f64);
        let leader = self
            .vehicles
            .iter()
            .filter_map(|v| on_route(v.pose().0, 2.0).map(|d| ((d - EGO_HALF[0] - CAR_HALF[0]).max(0.1), v.v)))
            .min_by(|a, b| a.0.total_cmp(&b.0));
        let pedestrian_close = self.walkers.iter().any(|w| on_route(w.position(), 3.5).is_some_and(|d| d < 25.0));
        let walker_block = self.walkers.iter().filter_map(|w| on_route(w.position(), 2.0).map(|d| ((d - EGO_HALF[0]).max(0.1), 0.0))).min_by(|a, b| a.0.total_cmp(&b.0));
        let leader = min_gap(leader, walker_block);
        // Unprotected left turn: before entering the junction, wait while an oncoming car would arrive within the
        // accepted gap.
        let yield_in = er
            .lefts
            .iter()
            .filter(|(e, _, _)| progress <= er.entries[*e].line && er.entries[*e].line < progress + 30)
            .find(|(e, din, gap)| {
                let node = self.town.nodes[er.entries[*e].node];
                self.vehicles.iter().any(|v| {
                    let (p, yaw) = v.pose();
                    let (rx, ry) = (p[0] - node[0], p[1] - node[1]);
                    let beyond = rx * din[0] + ry * din[1]; // > 0: on the far side, i.e. oncoming
                    let heading_back = yaw.cos() * din[0] + yaw.sin() * din[1] < -0.7;
                    let dist = rx.hypot(ry);
                    heading_back && beyond > -2.0 && dist < 45.0 && dist / v.v.max(0.5) < *gap
                })
            })
            .map(|(e, _, _)| to_line(&er.entries[*e]).max(0.1));
        Situation { red_light_in, leader, pedestrian_close, yield_in, stop_in, hazard_in: self.forecast_conflict() }
    }

    /// Privileged collision forecast (as CARLA's autopilot does with its actors' future boxes): the ego moved along
    /// its route at its speed (at least 3 m/s, so a standing ego looks before it goes) against every vehicle moved
    /// along its own route and every walker along its path, 0.25–3 s ahead. Returns the route distance to the first
    /// predicted contact. Vehicles behind the ego going its way are its followers' business.
    pub fn forecast_conflict(&self) -> Option<f64> {
        let er = &self.ego_route;
        let v = self.ego.v.max(3.0);
        let (eh, ey) = (self.ego.yaw.cos(), self.ego.yaw.sin());
        let relevant: Vec<&Vehicle> = self
            .vehicles
            .iter()
            .filter(|o| {
                let (p, yaw) = o.pose();
                let behind = (p[0] - self.ego.x) * eh + (p[1] - self.ego.y) * ey < -EGO_HALF[0];
                let same_way = yaw.cos() * eh + yaw.sin() * ey > 0.7;
                !(behind && same_way) && (p[0] - self.ego.x).hypot(p[1] - self.ego.y) < 60.0
            })
            .collect();
        let walkers: Vec<&Walker> = self.walkers.iter().filter(|w| {
            let p = w.position();
            (p[0] - self.ego.x).hypot(p[1] - self.ego.y) < 40.0
        }).collect();
        for k in 1..=12 {
            let t = 0.25 * k as f64;
            let d = v * t;
            let (p, yaw) = pose_on(&er.route, (er.progress as f64 + d).min((er.route.len() - 2) as f64));
            let ego_box = (p, yaw, [EGO_HALF[0] + 0.5, EGO_HALF[1] + 0.3]);
            let hit_vehicle = relevant.iter().any(|o| {
                let s = match o.script {
                    Script::HoldUntil(until) if self.time + t < until => o.s,
                    _ => o.s + o.v * t,
                };
                let (q, qyaw) = pose_on(&o.route, s);
                boxes_overlap(ego_box, (q, qyaw, [CAR_HALF[0], CAR_HALF[1]]))
            });
            let hit_walker = walkers.iter().any(|w| boxes_overlap(ego_box, (w.position_in(t), 0.0, [WALKER_HALF[0] + 0.3, WALKER_HALF[1] + 0.3])));
            if hit_vehicle || hit_walker {
                return Some((d - 1.0).max(0.1));
            }
        }
        None
    }

    /// Advance by `dt` with the ego's control; records infractions.
    pub fn step(&mut self, throttle: f64, brake: f64, steer: f64, reverse: bool, dt: f64) {
        let obstacles: Vec<Option<(f64, f64)>> = (0..self.vehicles.len()).map(|i| self.vehicle_obstacle(i)).collect();
        let time = self.time;
        for (v, obstacle) in self.vehicles.iter_mut().zip(obstacles) {
            let a = match &mut v.script {
                Script::HoldUntil(until) if time < *until => {
                    v.v = 0.0;
                    0.0
                }
                Script::HardBrakeAt { at, stopped_at } if time >= *at => match stopped_at {
                    None if v.v > 0.0 => -HARD_BRAKE,
                    None => {
                        *stopped_at = Some(time);
                        0.0
                    }
                    Some(t) if time - *t < 2.0 => 0.0,
                    Some(_) => idm_accel(v.v, v.v0, obstacle.map(|o| o.0), obstacle.map_or(0.0, |o| v.v - o.1)),
                },
                _ => idm_accel(v.v, v.v0, obstacle.map(|o| o.0), obstacle.map_or(0.0, |o| v.v - o.1)),
            };
            v.v = (v.v + a * dt).max(0.0);
            v.s += v.v * dt;
            // Stop signs: halting with the front near the line satisfies the sign.
            for (ei, e) in v.entries.iter().enumerate() {
                let to_line = e.line as f64 - v.s - CAR_HALF[0];
                if e.control == JunctionControl::Stop && v.v < 0.1 && (-0.5..STOP_ZONE).contains(&to_line) && !v.stopped.contains(&ei) {
                    v.stopped.push(ei);
                }
            }
        }
        self.vehicles.retain(|v| !(v.despawn && v.s >= (v.route.len() - 2) as f64));
        for v in &mut self.vehicles {
            if v.s >= (v.route.len() - 2) as f64 {
                v.s = 0.0; // loop the route
                v.v = 0.0;
                v.stopped.clear();
            }
        }
        for w in &mut self.walkers {
            w.t += dt;
        }
        let before = self.ego.clone();
        self.ego.step_in_gear(throttle, brake, steer, reverse, dt);
        // Contacts at the pose the control drove into; then the collision response: the ego stops where it was,
        // as a rigid body stopped by what it hit would, and the episode carries on from there.
        let contacts = self.ego_contacts();
        if !contacts.is_empty() {
            self.ego = Bicycle { v: 0.0, ..before };
        }
        let in_junction = self.ego_in_junction(0.0);
        let lanes = LaneGeometry { lane_width: self.town.cfg.lane_width, parking_width: self.town.cfg.parking_width };
        let er = &mut self.ego_route;
        let from = er.progress;
        er.progress = advance_progress(&er.route, er.progress, [self.ego.x, self.ego.y]);
        er.criteria.update(&er.route, &er.cum, from, er.progress, [self.ego.x, self.ego.y], in_junction, lanes, self.time + dt);
        for i in 0..er.entries.len() {
            let e = er.entries[i];
            // The expert's own bookkeeping (it waits at a sign until it has halted near the line); the
            // leaderboard's stop-sign rule is judged below, apart from it.
            let to_line = e.line as f64 - er.progress as f64 - EGO_HALF[0];
            if e.control == JunctionControl::Stop && self.ego.v < 0.1 && (-0.5..STOP_ZONE).contains(&to_line) {
                er.halted[i] = true;
            }
            // Red lights are judged when the ego crosses the stop line.
            if er.passed[i] || er.progress < e.line {
                continue;
            }
            er.passed[i] = true;
            let light = self.lights.state(self.time, phase_group(&self.town, e.link), self.light_offset[e.node]);
            if e.control == JunctionControl::Light && light == LightState::Red {
                self.infractions.push((self.time, Infraction::RedLight));
            }
        }
        let stop_lines = er.entries.iter().enumerate().filter(|(_, e)| e.control == JunctionControl::Stop).map(|(i, e)| (i, er.arc_at(e.line)));
        for _ in self.stop_signs.update(stop_lines, er.arc_at(er.progress), self.ego.v) {
            self.infractions.push((self.time, Infraction::StopSign));
        }
        // Collisions, counted as the leaderboard's CollisionTest counts them.
        let ego_xy = [self.ego.x, self.ego.y];
        self.collisions.update(ego_xy, self.time);
        for (other, kind) in contacts {
            if self.collisions.counts(other, ego_xy, self.time) {
                if let Contact::Static(i) = other {
                    self.static_hits.push(self.town.boxes[i].class);
                }
                self.infractions.push((self.time, kind));
            }
        }
        self.time += dt;
    }

    /// What the ego's box overlaps now: traffic vehicles, walkers and the town's boxes, with the infraction each is.
    fn ego_contacts(&self) -> Vec<(Contact, Infraction)> {
        let ego_box = ([self.ego.x, self.ego.y], self.ego.yaw, [EGO_HALF[0], EGO_HALF[1]]);
        let mut contacts = vec![];
        for v in &self.vehicles {
            let (p, yaw) = v.pose();
            if boxes_overlap(ego_box, (p, yaw, [CAR_HALF[0], CAR_HALF[1]])) {
                contacts.push((Contact::Vehicle(v.id), Infraction::CollisionVehicle));
            }
        }
        for (i, w) in self.walkers.iter().enumerate() {
            if boxes_overlap(ego_box, (w.position(), 0.0, [WALKER_HALF[0], WALKER_HALF[1]])) {
                contacts.push((Contact::Walker(i), Infraction::CollisionPedestrian));
            }
        }
        for (i, b) in self.town.boxes.iter().enumerate() {
            if boxes_overlap(ego_box, ([b.center[0], b.center[1]], b.yaw, [b.half[0], b.half[1]])) {
                contacts.push((Contact::Static(i), Infraction::CollisionStatic));
            }
        }
        contacts
    }

    /// Is the ego inside (or within `margin` m of) a junction box?
    pub fn ego_in_junction(&self, margin: f64) -> bool {
        let r = self.town.road_half_width() + 2.0 + margin;
        self.ego_route.junctions.iter().any(|&n| (self.town.nodes[n][0] - self.ego.x).hypot(self.town.nodes[n][1] - self.ego.y) < r)
    }

    /// The scene for the sensors: town + traffic + walkers + the light heads (the ego itself is not rendered).
    pub fn scene(&self) -> Scene {
        let mut s = self.town.scene();
        for v in &self.vehicles {
            let (p, yaw) = v.pose();
            s.boxes.push(Box3 { center: [p[0], p[1], CAR_HALF[2]], half: CAR_HALF, yaw, color: v.color, class: Class::Vehicle });
        }
        for w in &self.walkers {
            let p = w.position();
            s.boxes.push(Box3 { center: [p[0], p[1], WALKER_HALF[2]], half: WALKER_HALF, yaw: 0.0, color: [230, 120, 40], class: Class::Pedestrian });
        }
        // The light heads in their current state: the camera is the only way the model can tell red from green.
        if self.light_heads_visible {
            for (i, &(n, _, k)) in self.town.lights.iter().enumerate() {
                s.boxes.extend(self.town.light_head(i, lamp_color(self.light(n, k))));
            }
        }
        s.build_index();
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::dynamics::{Expert, ExpertConfig};
    use crate::sim::town::TownConfig;

    /// A `+` junction: centre 0, arms W 1, E 2, S 3, N 4, all signalised.
    fn plus_town() -> Town {
        let cfg = TownConfig { seed: 0, ..Default::default() };
        let nodes = vec![[0.0, 0.0], [-120.0, 0.0], [120.0, 0.0], [0.0, -120.0], [0.0, 120.0]];
        let links = vec![(0, 1), (0, 2), (0, 3), (0, 4)];
        let mut t = Town::from_graph(cfg, nodes, links, &[0.0; 4]);
        t.lights = (0..4).map(|k| (0, [0.0, 0.0], k)).collect();
        t
    }

    #[test]
    fn a_car_at_the_stop_line_sees_its_light_in_the_camera() {
        // Ego waiting at the W approach's stop line (heading east, right lane). Its light's lamp is on the far side,
        // ~19.5 m ahead of the camera and 3 m above it: a 0.8 m plate, ~15 px across at f = 358.5 px.
        let mut w = World::new(plus_town(), 0, 0, &[1, 0, 4], 1);
        w.lights = LightCycle { green_s: 20.0, yellow_s: 2.0, all_red_s: 1.0 };
        w.light_offset = vec![0.0; 5];
        w.ego.x = -11.5;
        w.ego.y = -1.75;
        w.ego.yaw = 0.0;
        let cam = crate::sim::sensors::Camera::default();
        let near = |p: &[u8], want: [u8; 3]| (0..3).all(|k| (p[k] as i32 - want[k] as i32).abs() < 40);
        let count = |img: &[u8], want: [u8; 3]| img.chunks_exact(3).filter(|p| near(p, want)).count();
        let mut seen = vec![];
        for t in (0..46).map(|s| s as f64) {
            w.time = t;
            let state = w.light(0, 0);
            if seen.contains(&state) {
                continue;
            }
            seen.push(state);
            let pose = crate::sim::geometry::EgoPose { x: w.ego.x, y: w.ego.y, yaw: w.ego.yaw };
            let img = cam.render(&w.scene(), &pose);
            let (red, green) = (count(&img, lamp_color(LightState::Red)), count(&img, lamp_color(LightState::Green)));
            match state {
                LightState::Red => assert!(red > 120 && green < 5, "red light: {red} red, {green} green pixels"),
                LightState::Green => assert!(green > 120 && red < 5, "green light: {red} red, {green} green pixels"),
                LightState::Yellow => assert!(count(&img, lamp_color(LightState::Yellow)) > 120 && red < 5 && green < 5),
            }
            // The lamp is above the horizon, near the image centre (the lane centre is straight ahead).
            let want = lamp_color(state);
            let rows: Vec<usize> = img.chunks_exact(3).enumerate().filter(|(_, p)| near(p, want)).map(|(i, _)| i / cam.width as usize).collect();
            assert!(rows.iter().all(|&r| r < cam.height as usize / 2), "{state:?} lamp below the horizon");
            // The ablation that hides the heads leaves no lamp colour in view.
            let hidden = World { light_heads_visible: false, ..w.clone() };
            assert!(count(&cam.render(&hidden.scene(), &pose), want) < 5, "{state:?} lamp seen with the heads hidden");
        }
        assert_eq!(seen.len(), 3, "the cycle shows all three states");
        // The heads are for the sensors only: a car under one is no collision.
        assert!(w.town.boxes.iter().all(|b| b.class != Class::TrafficLight));
    }

    #[test]
    fn static_collisions_record_what_was_hit() {
        // Box 0 a pole, box 1 a parked car, both on the ego's lane ahead; the ego is moved onto each in turn.
        let mut town = plus_town();
        town.boxes = vec![
            Box3 { center: [-100.0, -1.75, 1.0], half: [0.2, 0.2, 1.0], yaw: 0.0, color: [0; 3], class: Class::Pole },
            Box3 { center: [-80.0, -1.75, 0.75], half: [2.2, 0.95, 0.75], yaw: 0.0, color: [0; 3], class: Class::Vehicle },
        ];
        let mut w = World::new(town, 0, 0, &[1, 0, 4], 1);
        for x in [-100.0, -80.0] {
            w.ego.x = x;
            w.ego.y = -1.75;
            w.step(0.0, 1.0, 0.0, false, 0.05);
        }
        assert_eq!(w.static_hits, vec![Class::Pole, Class::Vehicle]);
        assert_eq!(w.infractions.iter().filter(|(_, k)| *k == Infraction::CollisionStatic).count(), 2);
    }

    fn expert_for(w: &World) -> Expert {
        let junctions = w.ego_route.junctions.iter().map(|&n| w.town.nodes[n]).collect();
        Expert::new(ExpertConfig::default(), w.ego_route.route.clone(), junctions)
    }

    /// Ego W → centre → N (a left turn) against oncoming cars E → centre → W; returns (min ego speed in the
    /// 15 m before the stop line, the time the ego crossed the line, collided).
    fn unprotected_left(gap_s: f64) -> (f64, f64, bool) {
        let town = plus_town();
        let mut w = World::new(town, 0, 0, &[1, 0, 4], 1);
        w.ego.v = 8.0;
        w.lights = LightCycle { green_s: 1000.0, yellow_s: 1.0, all_red_s: 1.0 }; // E–W green throughout
        w.light_offset = vec![0.0; 5];
        assert_eq!(w.ego_route.lefts.len(), 1, "W → N is a left turn");
        w.ego_route.lefts[0].2 = gap_s;
        let oncoming = w.town.lane_route(&[2, 0, 1]);
        let entries = junction_entries(&w.town, &oncoming, &[2, 0, 1]);
        // A platoon 2.5 s apart, timed to reach the junction with the ego: no gap of 6 s until it has passed.
        for s0 in [5.0, 25.0, 45.0] {
            w.add_vehicle(Vehicle::new(0, oncoming.clone(), entries.clone(), s0, 8.0, 8.0, [0, 0, 0]));
        }
        let line = w.ego_route.entries[w.ego_route.lefts[0].0].line;
        let mut ex = expert_for(&w);
        let (mut vmin, mut crossed) = (f64::MAX, f64::NAN);
        for _ in 0..20 * 60 {
            let sit = w.ego_situation();
            let c = ex.step(&w.ego, &sit);
            w.step(c.throttle, c.brake, c.steer, false, 0.05);
            let p = w.ego_route.progress;
            if (line as f64 - p as f64) < 15.0 && p <= line {
                vmin = vmin.min(w.ego.v);
            }
            if p > line && crossed.is_nan() {
                crossed = w.time;
            }
            if w.ego_route.done() {
                break;
            }
        }
        assert!(w.ego_route.done());
        (vmin, crossed, w.infractions.iter().any(|(_, k)| *k == Infraction::CollisionVehicle))
    }

    #[test]
    fn unprotected_left_turn_gap_acceptance_changes_the_behaviour() {
        let (v_cautious, t_cautious, hit_cautious) = unprotected_left(6.0);
        assert!(v_cautious < 1.0 && !hit_cautious, "a 6 s gap: waits for the oncoming cars ({v_cautious:.2} m/s)");
        let (_, t_bold, hit_bold) = unprotected_left(0.0);
        assert!(!hit_bold, "the collision forecast still keeps the bold expert safe");
        assert!(t_bold + 2.0 < t_cautious, "no gap required: turns earlier ({t_bold:.1} s vs {t_cautious:.1} s)");
    }

    #[test]
    fn the_ego_stops_at_what_it_hits_and_the_drive_goes_on() {
        // A wall across the ego's lane 30 m ahead; full throttle into it for 15 s.
        let mut town = plus_town();
        town.lights.clear();
        let mut w = World::new(town.clone(), 0, 0, &[1, 0, 2], 1);
        let (x0, y0, yaw) = (w.ego.x, w.ego.y, w.ego.yaw);
        let ahead = [x0 + 30.0 * yaw.cos(), y0 + 30.0 * yaw.sin()];
        w.town.boxes.push(Box3 { center: [ahead[0], ahead[1], 1.0], half: [0.3, 3.0, 1.0], yaw, color: [90; 3], class: Class::Building });
        let wall = ([ahead[0], ahead[1]], yaw, [0.3, 3.0]);
        let mut stopped_at = None;
        for k in 0..300 {
            w.step(1.0, 0.0, 0.0, false, 0.05);
            let ego_box = ([w.ego.x, w.ego.y], w.ego.yaw, [EGO_HALF[0], EGO_HALF[1]]);
            assert!(!boxes_overlap(ego_box, wall), "tick {k}: the ego is never left inside the wall");
            if w.ego.v == 0.0 && stopped_at.is_none() {
                stopped_at = Some((w.ego.x, w.ego.y));
            }
        }
        let (sx, sy) = stopped_at.expect("the impact stops the ego");
        let front = (sx - x0).hypot(sy - y0) + EGO_HALF[0];
        assert!((front - (30.0 - 0.3)).abs() < 1.5, "stopped with its front at the wall: {front:.2} m");
        // Pushing into the wall for the rest of the 15 s is one collision: the ego stays where it was stopped.
        assert_eq!(w.infractions.iter().filter(|(_, k)| *k == Infraction::CollisionStatic).count(), 1, "{:?}", w.infractions);
        assert!((w.ego.x - sx).hypot(w.ego.y - sy) < 1.0, "still at the wall");
        assert_eq!(w.static_hits, vec![Class::Building]);
    }

    #[test]
    fn stop_signs_are_obeyed_by_the_expert_and_judged_for_the_ego() {
        let mut town = plus_town();
        town.lights.clear();
        town.stop_signs = (0..4).map(|k| (0, [0.0, 0.0], k)).collect();
        let run = |expert: bool| {
            let mut w = World::new(town.clone(), 0, 0, &[1, 0, 2], 1);
            let mut ex = expert_for(&w);
            let mut vmin_near_line = f64::MAX;
            let line = w.ego_route.entries[0].line;
            for _ in 0..20 * 60 {
                let sit = w.ego_situation();
                let c = if expert { ex.step(&w.ego, &sit) } else {
                    // Cruise control at 6 m/s that ignores the sign (pure pursuit from the expert).
                    let mut c = ex.step(&w.ego, &Situation::default());
                    (c.throttle, c.brake) = if w.ego.v < 6.0 { (0.5, 0.0) } else { (0.0, 0.0) };
                    c
                };
                w.step(c.throttle, c.brake, c.steer, false, 0.05);
                if w.ego_route.progress + 10 > line && w.ego_route.progress <= line {
                    vmin_near_line = vmin_near_line.min(w.ego.v);
                }
                if w.ego_route.done() {
                    break;
                }
            }
            (vmin_near_line, w.infractions.clone(), w.ego_route.done())
        };
        let (v, inf, done) = run(true);
        assert!(done && v < 0.1 && inf.is_empty(), "expert halts and drives on: {v} {inf:?}");
        let (v, inf, _) = run(false);
        assert!(v > 3.0 && inf.iter().filter(|(_, k)| *k == Infraction::StopSign).count() == 1, "running the sign is one infraction: {inf:?}");
        assert_eq!(Infraction::StopSign.penalty(), 0.8);
    }

    #[test]
    fn traffic_gives_way_inside_junctions() {
        // Two cars on crossing approaches reach an unsignalised junction together; the second waits until the
        // first has left the junction box, and they never overlap.
        let mut town = plus_town();
        town.lights.clear();
        let mut w = World::new(town, 0, 0, &[3, 0, 4], 1);
        w.ego = Bicycle { x: 0.0, y: -500.0, yaw: 0.0, v: 0.0, backward: false }; // out of the way
        let (ra, rb) = (w.town.lane_route(&[1, 0, 2]), w.town.lane_route(&[3, 0, 4]));
        let (ea, eb) = (junction_entries(&w.town, &ra, &[1, 0, 2]), junction_entries(&w.town, &rb, &[3, 0, 4]));
        let a = w.add_vehicle(Vehicle::new(0, ra.clone(), ea.clone(), ea[0].line as f64 - 20.0, 6.0, 6.0, [0; 3]));
        let b = w.add_vehicle(Vehicle::new(0, rb, eb.clone(), eb[0].line as f64 - 22.0, 6.0, 6.0, [0; 3]));
        let mut waited = false;
        for _ in 0..20 * 20 {
            w.step(0.0, 1.0, 0.0, false, 0.05);
            let (va, vb) = (w.vehicles.iter().find(|v| v.id == a).unwrap(), w.vehicles.iter().find(|v| v.id == b).unwrap());
            let (pa, ya) = va.pose();
            let (pb, yb) = vb.pose();
            assert!(!boxes_overlap((pa, ya, [CAR_HALF[0], CAR_HALF[1]]), (pb, yb, [CAR_HALF[0], CAR_HALF[1]])), "cars collide at {:.1} s", w.time);
            if va.inside().is_some() && vb.v < 0.5 && vb.s < eb[0].line as f64 {
                waited = true;
            }
        }
        assert!(waited, "the second car waited for the first");
    }

    #[test]
    fn overlap_by_hand() {
        let a = ([0.0, 0.0], 0.0, [2.0, 1.0]);
        assert!(boxes_overlap(a, ([3.9, 0.0], 0.0, [2.0, 1.0])));
        assert!(!boxes_overlap(a, ([4.1, 0.0], 0.0, [2.0, 1.0])));
        // Rotated 45°: its corner reaches 1.414 along x.
        assert!(boxes_overlap(a, ([3.3, 0.0], std::f64::consts::FRAC_PI_4, [1.0, 1.0])));
        assert!(!boxes_overlap(a, ([3.5, 0.0], std::f64::consts::FRAC_PI_4, [1.0, 1.0])));
    }


    #[test]
    fn expert_drives_through_traffic_without_infractions() {
        let town = Town::generate(TownConfig { seed: 4, stop_sign_share: 0.0, ..Default::default() });
        // The first seeded route through at least two signalised junctions.
        let j = (11..).map(|r| town.random_route(r, 3)).find(|j| {
            let route = town.lane_route(j);
            junction_entries(&town, &route, j).iter().filter(|e| e.control == JunctionControl::Light).count() >= 2
        }).unwrap();
        let mut world = World::new(town, 12, 6, &j, 5);
        // Short greens, so that a red light on the way is all but certain (the run is seeded, so it is certain).
        world.lights = LightCycle { green_s: 6.0, yellow_s: 2.0, all_red_s: 1.0 };
        let mut ex = expert_for(&world);
        let mut stopped_at_red = false;
        for _ in 0..20 * 240 {
            let sit = world.ego_situation();
            let c = ex.step(&world.ego, &sit);
            if sit.red_light_in.is_some_and(|d| d < 15.0) && world.ego.v < 1.0 {
                stopped_at_red = true;
            }
            world.step(c.throttle, c.brake, c.steer, false, 0.05);
            if world.ego_route.done() {
                break;
            }
        }
        let er = &world.ego_route;
        assert!(er.done(), "route completed within 240 s (progress {}/{})", er.progress, er.route.len());
        assert!(world.infractions.is_empty(), "{:?}", world.infractions);
        assert!(stopped_at_red, "the expert slowed down for a red light ({} on the route)", world.ego_lights().count());
    }
}
