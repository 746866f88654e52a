//! A running world: the town, traffic vehicles that follow their own routes with IDM and obey the lights,
//! pedestrians crossing the road, the ego, and the infractions the scoring needs (collisions, red lights).
use super::dynamics::{idm_accel, phase_group, Bicycle, LightCycle, LightState, Situation};
use super::geometry::{Box3, Class, Scene};
use super::town::Town;
use rand::{Rng, SeedableRng};
use serde::Serialize;

pub const EGO_HALF: [f64; 3] = [2.45, 1.05, 0.8];
pub const CAR_HALF: [f64; 3] = [2.2, 0.95, 0.75];
pub const WALKER_HALF: [f64; 3] = [0.3, 0.3, 0.9];

/// A traffic vehicle: a dense lane route and a position (arc index, fractional) along it.
#[derive(Debug, Clone)]
pub struct Vehicle {
    pub route: Vec<[f64; 2]>,
    pub s: f64,
    pub v: f64,
    pub v0: f64,
    pub color: [u8; 3],
    /// (route index of the stop line, junction node, approach link) for each light on the route.
    stops: Vec<(usize, usize, usize)>,
}

impl Vehicle {
    pub fn pose(&self) -> ([f64; 2], f64) {
        pose_on(&self.route, self.s)
    }
}

fn pose_on(route: &[[f64; 2]], s: f64) -> ([f64; 2], f64) {
    let i = (s.floor() as usize).min(route.len() - 2);
    let f = (s - i as f64).clamp(0.0, 1.0);
    let (a, b) = (route[i], route[i + 1]);
    ([a[0] + (b[0] - a[0]) * f, a[1] + (b[1] - a[1]) * f], (b[1] - a[1]).atan2(b[0] - a[0]))
}

/// A pedestrian walking across a road between two sidewalk points.
#[derive(Debug, Clone)]
pub struct Walker {
    pub from: [f64; 2],
    pub to: [f64; 2],
    pub t: f64,
    pub speed: f64,
    /// Seconds to wait on the sidewalk before starting.
    pub delay: f64,
}

impl Walker {
    pub fn position(&self) -> [f64; 2] {
        let len = (self.to[0] - self.from[0]).hypot(self.to[1] - self.from[1]);
        let f = ((self.t - self.delay).max(0.0) * self.speed / len).clamp(0.0, 1.0);
        [self.from[0] + (self.to[0] - self.from[0]) * f, self.from[1] + (self.to[1] - self.from[1]) * f]
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub enum Infraction {
    CollisionVehicle,
    CollisionPedestrian,
    CollisionStatic,
    RedLight,
}

pub struct World {
    pub town: Town,
    pub lights: LightCycle,
    /// Per-junction phase offsets (s).
    pub light_offset: Vec<f64>,
    pub vehicles: Vec<Vehicle>,
    pub walkers: Vec<Walker>,
    pub ego: Bicycle,
    pub time: f64,
    pub infractions: Vec<(f64, Infraction)>,
    /// Lights already passed by the ego (junction, link), so each counts once.
    ego_lights_checked: Vec<(usize, usize)>,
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

impl World {
    /// A world with `n_vehicles` traffic cars and `n_walkers` pedestrians (seeded) and the ego at rest at `ego`.
    pub fn new(town: Town, n_vehicles: usize, n_walkers: usize, ego: Bicycle, seed: u64) -> Self {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let light_offset = (0..town.nodes.len()).map(|_| rng.gen_range(0.0..32.0)).collect();
        let mut w = Self { town, lights: LightCycle::default(), light_offset, vehicles: vec![], walkers: vec![], ego, time: 0.0, infractions: vec![], ego_lights_checked: vec![] };
        for k in 0..n_vehicles {
            let j = w.town.random_route(seed.wrapping_mul(7919).wrapping_add(k as u64), 3);
            let route = w.town.lane_route(&j);
            let stops = w.stops_on(&route, &j);
            let s = rng.gen_range(0.0..(route.len() as f64 * 0.5));
            let (p, _) = pose_on(&route, s);
            if (p[0] - ego.x).hypot(p[1] - ego.y) < 15.0 {
                continue; // do not spawn on top of the ego
            }
            let color = [[180, 30, 30], [30, 80, 180], [200, 200, 200], [40, 40, 40], [220, 180, 40]][k % 5];
            w.vehicles.push(Vehicle { route, s, v: 0.0, v0: rng.gen_range(6.0..9.0), color, stops });
        }
        for _ in 0..n_walkers {
            let k = rng.gen_range(0..w.town.links.len());
            let (a, b) = w.town.links[k];
            let (pa, pb) = (w.town.nodes[a], w.town.nodes[b]);
            let len = (pb[0] - pa[0]).hypot(pb[1] - pa[1]);
            let d = [(pb[0] - pa[0]) / len, (pb[1] - pa[1]) / len];
            let s = rng.gen_range(25.0..(len - 25.0).max(26.0));
            let side = w.town.road_half_width() + 1.0;
            let c = [pa[0] + d[0] * s, pa[1] + d[1] * s];
            let (from, to) = ([c[0] - d[1] * side, c[1] + d[0] * side], [c[0] + d[1] * side, c[1] - d[0] * side]);
            w.walkers.push(Walker { from, to, t: 0.0, speed: rng.gen_range(1.0..1.6), delay: rng.gen_range(0.0..20.0) });
        }
        w
    }

    /// Stop lines (route indices) before every signalised junction the route enters.
    pub fn stops_on(&self, route: &[[f64; 2]], junctions: &[usize]) -> Vec<(usize, usize, usize)> {
        let mut out = vec![];
        for w in junctions.windows(2) {
            let Some(k) = self.town.links.iter().position(|&(a, b)| (a == w[0] && b == w[1]) || (a == w[1] && b == w[0])) else { continue };
            if !self.town.lights.iter().any(|&(n, _, kk)| n == w[1] && kk == k) {
                continue;
            }
            // The stop line sits where the approach lane meets the junction box.
            let node = self.town.nodes[w[1]];
            let line_d = self.town.road_half_width() + 2.0;
            if let Some(i) = route.iter().position(|p| (p[0] - node[0]).hypot(p[1] - node[1]) <= line_d + 0.5) {
                out.push((i, w[1], k));
            }
        }
        out
    }

    /// Unprotected left turns on a route: (route index of the stop line, junction, unit approach direction).
    /// Left = the exit turns counter-clockwise from the approach by more than 30°.
    pub fn left_turns_on(&self, route: &[[f64; 2]], junctions: &[usize]) -> Vec<(usize, usize, [f64; 2])> {
        let stops = self.stops_on(route, junctions);
        let unit = |a: [f64; 2], b: [f64; 2]| {
            let l = (b[0] - a[0]).hypot(b[1] - a[1]);
            [(b[0] - a[0]) / l, (b[1] - a[1]) / l]
        };
        junctions
            .windows(3)
            .filter_map(|w| {
                let (a, n, b) = (self.town.nodes[w[0]], self.town.nodes[w[1]], self.town.nodes[w[2]]);
                let (din, dout) = (unit(a, n), unit(n, b));
                let cross = din[0] * dout[1] - din[1] * dout[0];
                let stop = stops.iter().find(|s| s.1 == w[1])?;
                (cross > 0.5).then_some((stop.0, w[1], din))
            })
            .collect()
    }

    pub fn light(&self, node: usize, link: usize) -> LightState {
        self.lights.state(self.time, phase_group(&self.town, link), self.light_offset[node])
    }

    fn vehicle_situation(&self, idx: usize) -> (Option<f64>, Option<(f64, f64)>) {
        let me = &self.vehicles[idx];
        let red = me
            .stops
            .iter()
            .filter(|(i, _, _)| (*i as f64) > me.s - 0.5)
            .find(|(_, n, k)| self.light(*n, *k) != LightState::Green)
            .map(|(i, _, _)| *i as f64 - me.s - CAR_HALF[0]);
        // Leader: any other car (or the ego) within 2 m of my route ahead, up to 50 m.
        let mut leader: Option<(f64, f64)> = None;
        let ahead = |p: [f64; 2]| -> Option<f64> {
            let i0 = me.s.floor() as usize;
            (i0..(i0 + 50).min(me.route.len())).find(|&i| (me.route[i][0] - p[0]).hypot(me.route[i][1] - p[1]) < 2.0).map(|i| i as f64 - me.s)
        };
        let others = self.vehicles.iter().enumerate().filter(|(j, _)| *j != idx).map(|(_, o)| (o.pose().0, o.v)).chain(std::iter::once(([self.ego.x, self.ego.y], self.ego.v)));
        for (p, v) in others {
            if let Some(d) = ahead(p) {
                let gap = d - 2.0 * CAR_HALF[0];
                if gap > -1.0 && leader.is_none_or(|(g, _)| gap < g) {
                    leader = Some((gap.max(0.1), v));
                }
            }
        }
        (red, leader)
    }

    /// What the ego's expert sees along its own route (privileged information).
    /// `left_turns`: from [`World::left_turns_on`], each with the gap (s) the expert accepts there (sampled per
    /// decision by the caller, so the same situation can go either way in the data).
    pub fn ego_situation(&self, route: &[[f64; 2]], progress: usize, stops: &[(usize, usize, usize)], left_turns: &[(usize, usize, [f64; 2], f64)]) -> Situation {
        let red_light_in = stops.iter().filter(|(i, _, _)| *i + 1 >= progress).find(|(_, n, k)| self.light(*n, *k) != LightState::Green).map(|(i, _, _)| *i as f64 - progress as f64 - EGO_HALF[0]);
        let end = (progress + 40).min(route.len());
        let on_route = |p: [f64; 2], w: f64| (progress..end).find(|&i| (route[i][0] - p[0]).hypot(route[i][1] - p[1]) < w).map(|i| (i - progress) as f64);
        let leader = self
            .vehicles
            .iter()
            .filter_map(|v| on_route(v.pose().0, 2.0).map(|d| ((d - EGO_HALF[0] - CAR_HALF[0]).max(0.1), v.v)))
            .min_by(|a, b| a.0.total_cmp(&b.0));
        let pedestrian_close = self.walkers.iter().any(|w| on_route(w.position(), 3.5).is_some_and(|d| d < 25.0));
        let walker_block = self.walkers.iter().filter_map(|w| on_route(w.position(), 2.0).map(|d| ((d - EGO_HALF[0]).max(0.1), 0.0))).min_by(|a, b| a.0.total_cmp(&b.0));
        let leader = match (leader, walker_block) {
            (Some(a), Some(b)) => Some(if a.0 < b.0 { a } else { b }),
            (a, b) => a.or(b),
        };
        // Unprotected left turn: before entering the junction, wait while an oncoming car would arrive within the
        // accepted gap.
        let yield_in = left_turns
            .iter()
            .filter(|(i, _, _, _)| progress <= *i && *i < progress + 30)
            .find(|(_, n, din, gap)| {
                let node = self.town.nodes[*n];
                self.vehicles.iter().any(|v| {
                    let (p, yaw) = v.pose();
                    let (rx, ry) = (p[0] - node[0], p[1] - node[1]);
                    let beyond = rx * din[0] + ry * din[1]; // > 0: on the far side, i.e. oncoming
                    let heading_back = yaw.cos() * din[0] + yaw.sin() * din[1] < -0.7;
                    let dist = rx.hypot(ry);
                    heading_back && beyond > -2.0 && dist < 45.0 && dist / v.v.max(0.5) < *gap
                })
            })
            .map(|(i, _, _, _)| (*i as f64 - progress as f64 - EGO_HALF[0]).max(0.1));
        Situation { red_light_in, leader, pedestrian_close, yield_in }
    }

    /// Advance by `dt` with the ego's control; records infractions.
    pub fn step(&mut self, throttle: f64, brake: f64, steer: f64, dt: f64, ego_stops: &[(usize, usize, usize)], ego_route: &[[f64; 2]], ego_progress: usize) {
        for i in 0..self.vehicles.len() {
            let (red, leader) = self.vehicle_situation(i);
            let obstacle = match (red, leader) {
                (Some(r), Some(l)) => Some(if r < l.0 { (r.max(0.1), 0.0) } else { l }),
                (Some(r), None) => Some((r.max(0.1), 0.0)),
                (None, l) => l,
            };
            let v = &mut self.vehicles[i];
            let a = idm_accel(v.v, v.v0, obstacle.map(|o| o.0), obstacle.map_or(0.0, |o| v.v - o.1));
            v.v = (v.v + a * dt).max(0.0);
            v.s += v.v * dt;
            if v.s >= (v.route.len() - 2) as f64 {
                v.s = 0.0; // loop the route
                v.v = 0.0;
            }
        }
        for w in &mut self.walkers {
            w.t += dt;
        }
        self.ego.step(throttle, brake, steer, dt);
        // Red light: crossing a stop line while the light is red.
        for &(i, n, k) in ego_stops {
            if self.ego_lights_checked.contains(&(n, k)) || i >= ego_route.len() {
                continue;
            }
            if ego_progress >= i {
                self.ego_lights_checked.push((n, k));
                if self.light(n, k) == LightState::Red {
                    self.infractions.push((self.time, Infraction::RedLight));
                }
            }
        }
        // Collisions (each actor once).
        let ego_box = ([self.ego.x, self.ego.y], self.ego.yaw, [EGO_HALF[0], EGO_HALF[1]]);
        let hit_vehicle = self.vehicles.iter().any(|v| {
            let (p, yaw) = v.pose();
            boxes_overlap(ego_box, (p, yaw, [CAR_HALF[0], CAR_HALF[1]]))
        });
        let hit_walker = self.walkers.iter().any(|w| boxes_overlap(ego_box, (w.position(), 0.0, [WALKER_HALF[0], WALKER_HALF[1]])));
        let hit_static = self.town.boxes.iter().any(|b| boxes_overlap(ego_box, ([b.center[0], b.center[1]], b.yaw, [b.half[0], b.half[1]])));
        for (hit, kind) in [(hit_vehicle, Infraction::CollisionVehicle), (hit_walker, Infraction::CollisionPedestrian), (hit_static, Infraction::CollisionStatic)] {
            // A collision counts again only after 2 s without contact of that kind.
            if hit && !self.infractions.iter().any(|(t, k)| *k == kind && self.time - *t < 2.0) {
                self.infractions.push((self.time, kind));
            }
        }
        self.time += dt;
    }

    /// The scene for the sensors: town + traffic + walkers (the ego itself is not rendered).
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
        let lights = (0..4).map(|k| (0, [0.0, 0.0], k)).collect();
        Town { cfg, nodes, links, boxes: vec![], lights }
    }

    /// Ego W → centre → N (a left turn) against oncoming cars E → centre → W; returns (min ego speed in the
    /// 15 m before the stop line, collided).
    fn unprotected_left(gap_s: f64) -> (f64, bool) {
        let town = plus_town();
        let j = vec![1, 0, 4];
        let route = town.lane_route(&j);
        let ego = Bicycle { x: route[0][0], y: route[0][1], yaw: 0.0, v: 8.0 };
        let mut w = World::new(town, 0, 0, ego, 1);
        w.lights = LightCycle { green_s: 1000.0, yellow_s: 1.0, all_red_s: 1.0 }; // E–W green throughout
        w.light_offset = vec![0.0; 5];
        let oncoming = w.town.lane_route(&[2, 0, 1]);
        let stops_o = w.stops_on(&oncoming, &[2, 0, 1]);
        // A platoon 2.5 s apart, timed to reach the junction with the ego: no gap of 6 s until it has passed.
        for s0 in [5.0, 25.0, 45.0] {
            w.vehicles.push(Vehicle { route: oncoming.clone(), s: s0, v: 8.0, v0: 8.0, color: [0, 0, 0], stops: stops_o.clone() });
        }
        let stops = w.stops_on(&route, &j);
        let lefts: Vec<_> = w.left_turns_on(&route, &j).into_iter().map(|(i, n, d)| (i, n, d, gap_s)).collect();
        assert_eq!(lefts.len(), 1, "W → N is a left turn");
        let mut ex = Expert::new(ExpertConfig::default(), route.clone(), vec![[0.0, 0.0]]);
        let mut vmin = f64::MAX;
        for _ in 0..20 * 60 {
            let sit = w.ego_situation(&route, ex.progress, &stops, &lefts);
            let c = ex.step(&w.ego, &sit);
            w.step(c.throttle, c.brake, c.steer, 0.05, &stops, &route, ex.progress);
            if (lefts[0].0 as f64 - ex.progress as f64) < 15.0 && ex.progress <= lefts[0].0 {
                vmin = vmin.min(w.ego.v);
            }
            if ex.done() {
                break;
            }
        }
        assert!(ex.done());
        (vmin, w.infractions.iter().any(|(_, k)| *k == Infraction::CollisionVehicle))
    }

    #[test]
    fn unprotected_left_turn_gap_acceptance_changes_the_behaviour() {
        let (v_cautious, hit_cautious) = unprotected_left(6.0);
        assert!(v_cautious < 1.0 && !hit_cautious, "a 6 s gap: waits for the oncoming car ({v_cautious:.2} m/s)");
        let (v_bold, _) = unprotected_left(0.0);
        assert!(v_bold > 3.0, "no gap required: turns without stopping ({v_bold:.2} m/s)");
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
        let town = Town::generate(TownConfig { seed: 4, ..Default::default() });
        let j = town.random_route(11, 3);
        let route = town.lane_route(&j);
        let yaw = (route[1][1] - route[0][1]).atan2(route[1][0] - route[0][0]);
        let ego = Bicycle { x: route[0][0], y: route[0][1], yaw, v: 0.0 };
        let mut world = World::new(town, 12, 6, ego, 5);
        // Short greens, so that a red light on the way is all but certain (the run is seeded, so it is certain).
        world.lights = LightCycle { green_s: 6.0, yellow_s: 2.0, all_red_s: 1.0 };
        let stops = world.stops_on(&route, &j);
        let lefts: Vec<_> = world.left_turns_on(&route, &j).into_iter().map(|(i, n, d)| (i, n, d, 4.0)).collect();
        let junctions: Vec<[f64; 2]> = j.iter().map(|&n| world.town.nodes[n]).collect();
        let mut ex = Expert::new(ExpertConfig::default(), route.clone(), junctions);
        let mut stopped_at_red = false;
        for _ in 0..20 * 240 {
            let sit = world.ego_situation(&route, ex.progress, &stops, &lefts);
            let c = ex.step(&world.ego, &sit);
            if sit.red_light_in.is_some_and(|d| d < 5.0) && world.ego.v < 0.1 {
                stopped_at_red = true;
            }
            world.step(c.throttle, c.brake, c.steer, 0.05, &stops, &route, ex.progress);
            if ex.done() {
                break;
            }
        }
        assert!(ex.done(), "route completed within 240 s (progress {}/{})", ex.progress, route.len());
        assert!(world.infractions.is_empty(), "{:?}", world.infractions);
        assert!(!stops.is_empty() && stopped_at_red, "the route has lights and the expert waited at a red one");
    }
}
