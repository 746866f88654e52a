//! Scripted adversarial scenarios in the spirit of the NHTSA pre-crash typology that CARLA's routes use. Each is
//! anchored on the ego's route and fires when the ego reaches its trigger point, timed against the ego's speed
//! then, so the conflict happens whatever the ego did before:
//! - a vehicle running a red light across a signalised junction the ego enters;
//! - an oncoming vehicle turning left across the ego's path at a junction the ego goes straight through;
//! - a pedestrian stepping out from behind a car parked at the ego's curb;
//! - the vehicle the ego follows braking hard;
//! - a car pulling out of the parking strip into the ego's lane (our roads have one lane per direction, so the
//!   cut-in comes from the curb).
use super::geometry::{Box3, Class};
use super::town::JunctionControl;
use super::world::{junction_entries, Entry, Script, Vehicle, Walker, World, CAR_HALF, EGO_HALF};
use serde::Serialize;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
pub enum ScenarioKind {
    RedLightRunner,
    OncomingLeftTurn,
    PedestrianBehindParkedCar,
    LeadHardBraking,
    CutIn,
}

impl ScenarioKind {
    pub const ALL: [ScenarioKind; 5] = [Self::RedLightRunner, Self::OncomingLeftTurn, Self::PedestrianBehindParkedCar, Self::LeadHardBraking, Self::CutIn];
}

#[derive(Debug, Clone)]
enum Action {
    /// Put `vehicle` on its route so that it reaches route index `meet` when the ego reaches its route index
    /// `ego_meet`.
    SpawnTimed { vehicle: Box<Vehicle>, meet: usize, ego_meet: usize },
    /// Let a held vehicle go at `speed`.
    Release { id: usize, speed: f64 },
    /// Make the vehicle brake hard if it is still the ego's leader.
    Brake { id: usize },
    /// Start a walker now.
    Walk { walker: usize },
}

#[derive(Debug, Clone)]
pub struct Scenario {
    pub kind: ScenarioKind,
    /// Ego route index that fires it.
    pub trigger: usize,
    pub fired: bool,
    action: Action,
}

/// Plan one scenario of each kind in `kinds` on the world's ego route (kinds with no suitable place are skipped).
/// Returns the kinds placed.
pub fn plan(world: &mut World, kinds: &[ScenarioKind]) -> Scenarios {
    let mut used: Vec<usize> = vec![];
    let mut list = vec![];
    for &kind in kinds {
        if let Some(sc) = plan_one(world, kind, &mut used) {
            list.push(sc);
        }
    }
    Scenarios { list }
}

/// The scenarios placed on a route. The episode owns them and fires them before each world step, so the world
/// itself knows nothing of scenarios.
#[derive(Debug, Clone, Default)]
pub struct Scenarios {
    list: Vec<Scenario>,
}

impl Scenarios {
    /// The kinds placed, in placement order.
    pub fn placed(&self) -> Vec<ScenarioKind> {
        self.list.iter().map(|s| s.kind).collect()
    }
}

fn unit(a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
    let l = (b[0] - a[0]).hypot(b[1] - a[1]).max(1e-9);
    [(b[0] - a[0]) / l, (b[1] - a[1]) / l]
}

fn cross(a: [f64; 2], b: [f64; 2]) -> f64 {
    a[0] * b[1] - a[1] * b[0]
}

fn far_enough(used: &[usize], i: usize) -> bool {
    used.iter().all(|&u| u.abs_diff(i) > 60)
}

fn plan_one(world: &mut World, kind: ScenarioKind, used: &mut Vec<usize>) -> Option<Scenario> {
    let er = world.ego_route.clone();
    let town = &world.town.clone();
    let route = &er.route;
    // Straight-road anchors: at least 35 m from every junction of the route and 60 m into it.
    let straight = |i: usize| er.junctions.iter().all(|&n| (town.nodes[n][0] - route[i][0]).hypot(town.nodes[n][1] - route[i][1]) > 35.0);
    let right_normal = |i: usize| {
        let d = unit(route[i], route[(i + 1).min(route.len() - 1)]);
        (d, [d[1], -d[0]])
    };
    // The junction the ego leaves an entry by, and where it goes next.
    let next_of = |e: &Entry| er.junctions.iter().position(|&n| n == e.node).and_then(|p| er.junctions.get(p + 1).copied());
    match kind {
        ScenarioKind::RedLightRunner | ScenarioKind::OncomingLeftTurn => {
            for e in er.entries.iter().filter(|e| e.line > 45 && e.control == JunctionControl::Light && far_enough(used, e.line)) {
                let Some(next) = next_of(e) else { continue };
                let n = e.node;
                let prev = er.junctions[er.junctions.iter().position(|&j| j == n).unwrap() - 1];
                let (din, dout) = (unit(town.nodes[prev], town.nodes[n]), unit(town.nodes[n], town.nodes[next]));
                let others: Vec<usize> = town.links.iter().filter_map(|&(a, b)| if a == n { Some(b) } else if b == n { Some(a) } else { None }).filter(|&f| f != prev && f != next).collect();
                let path = if kind == ScenarioKind::RedLightRunner {
                    // From a crossing road straight on (or wherever it can go but back).
                    others.iter().find_map(|&f| {
                        let dcar = unit(town.nodes[f], town.nodes[n]);
                        let exits = town.links.iter().filter_map(|&(a, b)| if a == n { Some(b) } else if b == n { Some(a) } else { None }).filter(|&x| x != f);
                        let x = exits.max_by(|&x, &y| {
                            let dx = unit(town.nodes[n], town.nodes[x]);
                            let dy = unit(town.nodes[n], town.nodes[y]);
                            (dx[0] * dcar[0] + dx[1] * dcar[1]).total_cmp(&(dy[0] * dcar[0] + dy[1] * dcar[1]))
                        })?;
                        Some(vec![f, n, x])
                    })
                } else {
                    // Ego goes straight; the oncoming car comes from the ego's exit and turns to its left.
                    if cross(din, dout).abs() > 0.5 {
                        continue;
                    }
                    let dcar = unit(town.nodes[next], town.nodes[n]);
                    others.iter().find(|&&f| cross(dcar, unit(town.nodes[n], town.nodes[f])) > 0.5).map(|&f| vec![next, n, f])
                };
                let Some(path) = path else { continue };
                let croute = town.lane_route(&path);
                let entries = junction_entries(town, &croute, &path);
                let Some(ce) = entries.first().copied() else { continue };
                let speed = if kind == ScenarioKind::RedLightRunner { 9.0 } else { 7.0 };
                let mut v = Vehicle::new(0, croute, entries, 0.0, speed, speed, [250, 120, 0]);
                v.reckless = true;
                v.despawn = true;
                used.push(e.line);
                // Both reach the junction box together (the left-turner a little after the ego enters).
                let (meet, ego_meet) = if kind == ScenarioKind::RedLightRunner { (ce.line + 4, e.line + 4) } else { (ce.line + 6, e.line + 2) };
                return Some(Scenario { kind, trigger: e.line.saturating_sub(30), fired: false, action: Action::SpawnTimed { vehicle: Box::new(v), meet, ego_meet } });
            }
            None
        }
        ScenarioKind::PedestrianBehindParkedCar | ScenarioKind::CutIn => {
            let i = (60..route.len().saturating_sub(40)).find(|&i| straight(i) && far_enough(used, i))?;
            used.push(i);
            let (d, r) = right_normal(i);
            // The parking strip's centre is lane/2 + parking/2 to the right of the lane centre.
            let off = (town.cfg.lane_width + town.cfg.parking_width) / 2.0;
            let at = |j: usize, o: f64| [route[j][0] + r[0] * o, route[j][1] + r[1] * o];
            let yaw = d[1].atan2(d[0]);
            if kind == ScenarioKind::PedestrianBehindParkedCar {
                let c = at(i, off);
                world.town.boxes.push(Box3 { center: [c[0], c[1], CAR_HALF[2] + 0.15], half: [CAR_HALF[0] + 0.3, CAR_HALF[1] + 0.05, CAR_HALF[2] + 0.15], yaw, color: [90, 90, 100], class: Class::Vehicle });
                // The walker waits just in front of the (van-sized) parked car, hidden from the ego approaching
                // from behind, then crosses to the far curb.
                let from = at(i + 4, off);
                let to = at(i + 4, -(town.cfg.lane_width * 1.5 + town.cfg.parking_width + 1.0));
                world.walkers.push(Walker { from, to, t: world.time, speed: 1.8, delay: f64::INFINITY });
                let walker = world.walkers.len() - 1;
                Some(Scenario { kind, trigger: i - 16, fired: false, action: Action::Walk { walker } })
            } else {
                // Its path: out of the strip along a smoothstep over 14 m, then the ego's lane.
                let path: Vec<[f64; 2]> = (i..route.len())
                    .map(|j| {
                        let u = ((j - i) as f64 / 14.0).min(1.0);
                        at(j, off * (1.0 - u * u * (3.0 - 2.0 * u)))
                    })
                    .collect();
                let entries = er.entries.iter().filter(|e| e.line > i + 14).map(|e| Entry { line: e.line - i, exit: e.exit - i, ..*e }).collect();
                let mut v = Vehicle::new(0, path, entries, 0.0, 0.0, 6.0, [40, 140, 200]);
                v.script = Script::HoldUntil(f64::INFINITY);
                v.despawn = true;
                let id = world.add_vehicle(v);
                Some(Scenario { kind, trigger: i - 20, fired: false, action: Action::Release { id, speed: 2.5 } })
            }
        }
        ScenarioKind::LeadHardBraking => {
            // The leader drives the ego's route from just ahead of it; it brakes hard on a straight stretch.
            let i = (110..route.len().saturating_sub(40)).find(|&i| straight(i) && far_enough(used, i))?;
            used.push(i);
            let mut v = Vehicle::new(0, route.clone(), er.entries.clone(), 20.0, 0.0, 7.0, [120, 40, 160]);
            v.despawn = true;
            let id = world.add_vehicle(v);
            Some(Scenario { kind, trigger: i, fired: false, action: Action::Brake { id } })
        }
    }
}

/// Fire every scenario whose trigger the ego has reached.
pub fn fire(world: &mut World, scenarios: &mut Scenarios) {
    let progress = world.ego_route.progress;
    let (now, v_ego) = (world.time, world.ego.v);
    let (ex, ey) = (world.ego.x, world.ego.y);
    for sc in scenarios.list.iter_mut().filter(|s| !s.fired && progress >= s.trigger) {
        sc.fired = true;
        match &sc.action {
            Action::SpawnTimed { vehicle, meet, ego_meet } => {
                let t_ego = (*ego_meet as f64 - progress as f64).max(0.0) / v_ego.max(5.0);
                let mut v = (**vehicle).clone();
                v.s = (*meet as f64 - v.v * t_ego).max(0.0);
                world.add_vehicle(v);
            }
            Action::Release { id, speed } => {
                if let Some(v) = world.vehicles.iter_mut().find(|v| v.id == *id) {
                    v.script = Script::HoldUntil(now);
                    v.v = *speed;
                }
            }
            Action::Brake { id } => {
                if let Some(v) = world.vehicles.iter_mut().find(|v| v.id == *id) {
                    let (p, _) = v.pose();
                    if (p[0] - ex).hypot(p[1] - ey) < 40.0 + EGO_HALF[0] {
                        v.script = Script::HardBrakeAt { at: now, stopped_at: None };
                    }
                }
            }
            Action::Walk { walker } => world.walkers[*walker].delay = world.walkers[*walker].t,
        }
    }
}
