//! World dynamics: a kinematic bicycle for the ego, traffic-light cycles, IDM car following, and the privileged
//! rule-based expert (route following with TF++'s target speeds, red-light and stop-sign stops, IDM distance
//! keeping, gap acceptance at unprotected left turns, and a privileged collision forecast).
use super::town::Town;
use serde::Serialize;

/// Kinematic bicycle (rear-axle reference), driven by CARLA-style throttle / brake / steer.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Bicycle {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    /// Speed (m/s, never negative), along the heading or, in reverse, against it.
    pub v: f64,
    /// Rolling backwards (in reverse gear).
    pub backward: bool,
}

/// Vehicle constants of the ego model.
pub const WHEELBASE: f64 = 2.9;
pub const MAX_STEER_RAD: f64 = 0.61; // ~35°
pub const MAX_ACCEL: f64 = 3.0; // m/s² at full throttle
pub const MAX_DECEL: f64 = 8.0; // m/s² at full brake
pub const DRAG: f64 = 0.05; // 1/s, rolling + air, linearised

impl Bicycle {
    /// One step of `dt` seconds. steer ∈ [−1, 1] is positive to the RIGHT (CARLA), so the yaw rate is negative.
    pub fn step(&mut self, throttle: f64, brake: f64, steer: f64, dt: f64) {
        self.step_in_gear(throttle, brake, steer, false, dt);
    }

    /// [`Self::step`] in forward or reverse gear. Against the way the car rolls, the throttle brakes until it
    /// stands; then the car moves the new way.
    pub fn step_in_gear(&mut self, throttle: f64, brake: f64, steer: f64, reverse: bool, dt: f64) {
        let (mut throttle, mut brake) = (throttle.clamp(0.0, 1.0), brake.clamp(0.0, 1.0));
        if reverse != self.backward {
            if self.v > 0.0 {
                (brake, throttle) = (brake.max(throttle), 0.0);
            } else {
                self.backward = reverse;
            }
        }
        let a = MAX_ACCEL * throttle - MAX_DECEL * brake - DRAG * self.v;
        let delta = -steer.clamp(-1.0, 1.0) * MAX_STEER_RAD;
        let v = if self.backward { -self.v } else { self.v };
        self.x += v * self.yaw.cos() * dt;
        self.y += v * self.yaw.sin() * dt;
        self.yaw += v / WHEELBASE * delta.tan() * dt;
        self.v = (self.v + a * dt).max(0.0);
    }
}

/// Intelligent Driver Model acceleration towards `v0` behind a leader at `gap` metres closing at `dv` = v − v_lead.
pub fn idm_accel(v: f64, v0: f64, gap: Option<f64>, dv: f64) -> f64 {
    const A: f64 = 2.0; // max acceleration
    const B: f64 = 3.0; // comfortable deceleration
    const S0: f64 = 4.0; // standstill gap
    const T: f64 = 1.2; // time headway
    let free = 1.0 - (v / v0.max(0.1)).powi(4);
    match gap {
        None => A * free,
        Some(s) => {
            let s_star = S0 + (v * T + v * dv / (2.0 * (A * B).sqrt())).max(0.0);
            A * (free - (s_star / s.max(0.1)).powi(2))
        }
    }
}

/// Two-phase light cycles per junction: links closer to the x axis get green first.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LightCycle {
    pub green_s: f64,
    pub yellow_s: f64,
    pub all_red_s: f64,
}

impl Default for LightCycle {
    fn default() -> Self {
        Self { green_s: 12.0, yellow_s: 3.0, all_red_s: 1.0 }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum LightState {
    Green,
    Yellow,
    Red,
}

impl LightCycle {
    pub fn period(&self) -> f64 {
        2.0 * (self.green_s + self.yellow_s + self.all_red_s)
    }

    /// State at time `t` for phase group 0 (east–west approaches) or 1 (north–south), with a per-junction offset.
    pub fn state(&self, t: f64, group: usize, offset: f64) -> LightState {
        let half = self.green_s + self.yellow_s + self.all_red_s;
        let mut u = (t + offset).rem_euclid(self.period());
        if group == 1 {
            u = (u + half).rem_euclid(self.period());
        }
        if u < self.green_s {
            LightState::Green
        } else if u < self.green_s + self.yellow_s {
            LightState::Yellow
        } else {
            LightState::Red
        }
    }
}

/// Which phase group an approach along link `k` belongs to.
pub fn phase_group(town: &Town, k: usize) -> usize {
    let (a, b) = town.links[k];
    let (pa, pb) = (town.nodes[a], town.nodes[b]);
    usize::from((pb[1] - pa[1]).abs() > (pb[0] - pa[0]).abs())
}

/// Expert settings (TF++ autopilot speeds).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ExpertConfig {
    pub cruise_speed: f64,
    pub junction_speed: f64,
    pub pedestrian_speed: f64,
    /// Within this distance of a junction centre the junction speed applies.
    pub junction_radius: f64,
    pub lookahead: f64,
}

impl Default for ExpertConfig {
    fn default() -> Self {
        Self { cruise_speed: 8.0, junction_speed: 5.0, pedestrian_speed: 2.0, junction_radius: 14.0, lookahead: 4.0 }
    }
}

/// What the expert sees of the world this tick (privileged).
#[derive(Debug, Clone, Default)]
pub struct Situation {
    /// Distance along the route to the next stop line with a red/yellow light, if any.
    pub red_light_in: Option<f64>,
    /// Bumper-to-bumper gap and speed of the leader on the route, if any.
    pub leader: Option<(f64, f64)>,
    /// A pedestrian within a few metres of the route ahead.
    pub pedestrian_close: bool,
    /// Distance to the stop line of an unprotected left turn where oncoming traffic is inside the accepted gap.
    pub yield_in: Option<f64>,
    /// Distance to a stop sign's line the ego has not yet halted at (or where the junction is still busy).
    pub stop_in: Option<f64>,
    /// Route distance to the first contact the collision forecast predicts.
    pub hazard_in: Option<f64>,
}

/// The route point nearest to `pos` among the next 30 from `progress` (the route is followed forwards only).
pub fn advance_progress(route: &[[f64; 2]], progress: usize, pos: [f64; 2]) -> usize {
    let d = |p: [f64; 2]| (p[0] - pos[0]).hypot(p[1] - pos[1]);
    let end = (progress + 30).min(route.len());
    (progress..end).map(|i| (i, d(route[i]))).min_by(|a, b| a.1.total_cmp(&b.1)).map_or(progress, |(i, _)| i)
}

/// Output of one expert step: CARLA-style control plus what it targeted.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ExpertControl {
    pub throttle: f64,
    pub brake: f64,
    pub steer: f64,
    pub target_speed: f64,
    pub hazard_brake: bool,
}

/// A route-following rule-based driver.
#[derive(Debug, Clone)]
pub struct Expert {
    pub cfg: ExpertConfig,
    /// Dense route points (1 m apart) in the world.
    pub route: Vec<[f64; 2]>,
    /// Index of the closest route point reached so far.
    pub progress: usize,
    pub junctions: Vec<[f64; 2]>,
}

impl Expert {
    pub fn new(cfg: ExpertConfig, route: Vec<[f64; 2]>, junctions: Vec<[f64; 2]>) -> Self {
        Self { cfg, route, progress: 0, junctions }
    }

    pub fn done(&self) -> bool {
        self.progress + 2 >= self.route.len()
    }

    fn advance(&mut self, ego: &Bicycle) {
        self.progress = advance_progress(&self.route, self.progress, [ego.x, ego.y]);
    }

    pub fn step(&mut self, ego: &Bicycle, sit: &Situation) -> ExpertControl {
        self.advance(ego);
        let c = &self.cfg;
        let in_junction = self.junctions.iter().any(|j| (j[0] - ego.x).hypot(j[1] - ego.y) < c.junction_radius);
        let mut target = if sit.pedestrian_close { c.pedestrian_speed } else if in_junction { c.junction_speed } else { c.cruise_speed };
        // IDM towards the target with the nearest obstacle: the leader, or a red light, a stop sign, a gap not
        // accepted or a forecast contact, each treated as a standing car.
        let mut obstacle = sit.leader;
        for d in [sit.red_light_in, sit.yield_in, sit.stop_in, sit.hazard_in].into_iter().flatten() {
            if obstacle.is_none_or(|(g, _)| d < g) {
                obstacle = Some((d, 0.0));
            }
        }
        let acc = idm_accel(ego.v, target, obstacle.map(|o| o.0), obstacle.map_or(0.0, |o| ego.v - o.1));
        let hazard = obstacle.is_some_and(|(g, _)| g < 2.0) || acc < -4.0;
        if hazard {
            target = 0.0;
        }
        let (throttle, brake) = if hazard {
            (0.0, 1.0)
        } else if acc >= 0.0 {
            (((acc + DRAG * ego.v) / MAX_ACCEL).clamp(0.0, 0.75), 0.0)
        } else {
            (0.0, (-acc / MAX_DECEL).clamp(0.0, 1.0))
        };
        // Pure pursuit on the route point `lookahead` metres ahead (scaled with speed).
        let la = (c.lookahead + 0.3 * ego.v).round() as usize;
        let aim = self.route[(self.progress + la).min(self.route.len() - 1)];
        let (dx, dy) = (aim[0] - ego.x, aim[1] - ego.y);
        let (s, co) = ego.yaw.sin_cos();
        let (ax, ay) = (co * dx + s * dy, -s * dx + co * dy); // ego frame, y left
        let l2 = (ax * ax + ay * ay).max(1e-6);
        let delta = (2.0 * WHEELBASE * ay / l2).atan();
        let steer = (-delta / MAX_STEER_RAD).clamp(-1.0, 1.0); // CARLA: positive = right
        ExpertControl { throttle, brake, steer, target_speed: target, hazard_brake: hazard }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::town::TownConfig;

    #[test]
    fn bicycle_by_hand() {
        // Coasting straight: x advances by v·dt, speed decays by the drag only.
        let mut b = Bicycle { x: 0.0, y: 0.0, yaw: 0.0, v: 10.0, backward: false };
        b.step(0.0, 0.0, 0.0, 0.05);
        assert!((b.x - 0.5).abs() < 1e-12 && b.y == 0.0);
        assert!((b.v - (10.0 - DRAG * 10.0 * 0.05)).abs() < 1e-12);
        // Full right steer at constant speed: yaw rate = −v/L·tan(δmax).
        let mut b = Bicycle { x: 0.0, y: 0.0, yaw: 0.0, v: 5.0, backward: false };
        b.step(DRAG * 5.0 / MAX_ACCEL, 0.0, 1.0, 0.1);
        assert!((b.yaw - (-5.0 / WHEELBASE * MAX_STEER_RAD.tan() * 0.1)).abs() < 1e-12);
        // Full brake stops without going backwards.
        let mut b = Bicycle { x: 0.0, y: 0.0, yaw: 0.0, v: 1.0, backward: false };
        b.step(0.0, 1.0, 0.0, 0.5);
        assert_eq!(b.v, 0.0);
    }

    #[test]
    fn reverse_gear_by_hand() {
        // From a standstill in reverse: the speed builds as forward, the car moves against its heading, and a
        // left steer (negative, CARLA) turns the nose right (yaw falls) as the rear swings left.
        let mut b = Bicycle { x: 0.0, y: 0.0, yaw: 0.0, v: 0.0, backward: false };
        b.step_in_gear(0.5, 0.0, -1.0, true, 0.1);
        assert!(b.backward && (b.v - MAX_ACCEL * 0.5 * 0.1).abs() < 1e-12 && b.x == 0.0);
        let v = b.v;
        b.step_in_gear(0.5, 0.0, -1.0, true, 0.1);
        assert!((b.x + v * 0.1).abs() < 1e-12, "{}", b.x);
        assert!((b.yaw - (-v / WHEELBASE * MAX_STEER_RAD.tan() * 0.1)).abs() < 1e-12, "{}", b.yaw);
        // Forward throttle while rolling back brakes until the car stands; only then does it drive forward.
        let mut b = Bicycle { x: 0.0, y: 0.0, yaw: 0.0, v: 1.0, backward: true };
        b.step_in_gear(1.0, 0.0, 0.0, false, 0.05);
        assert!(b.backward && (b.v - (1.0 - MAX_DECEL * 0.05 - DRAG * 1.0 * 0.05)).abs() < 1e-12 && b.x < 0.0);
        for _ in 0..10 {
            b.step_in_gear(1.0, 0.0, 0.0, false, 0.05);
        }
        assert!(!b.backward && b.v > 0.0);
    }

    #[test]
    fn idm_by_hand() {
        // Free road at half the desired speed: a·(1 − (1/2)⁴) = 2·15/16.
        assert!((idm_accel(4.0, 8.0, None, 0.0) - 1.875).abs() < 1e-12);
        // Standing at exactly the standstill gap is the equilibrium: a·(1 − 0 − (4/4)²) = 0.
        assert!(idm_accel(0.0, 8.0, Some(4.0), 0.0).abs() < 1e-12);
        // At half of it: a·(1 − 2²) = −6.
        assert!((idm_accel(0.0, 8.0, Some(2.0), 0.0) + 6.0).abs() < 1e-12);
    }

    #[test]
    fn light_cycle_alternates_groups() {
        let c = LightCycle::default();
        assert_eq!(c.state(0.0, 0, 0.0), LightState::Green);
        assert_eq!(c.state(0.0, 1, 0.0), LightState::Red);
        assert_eq!(c.state(13.0, 0, 0.0), LightState::Yellow);
        assert_eq!(c.state(17.0, 1, 0.0), LightState::Green);
        assert_eq!(c.state(17.0, 0, 0.0), LightState::Red);
        // Never both green.
        for i in 0..640 {
            let t = i as f64 * 0.05;
            assert!(!(c.state(t, 0, 3.0) == LightState::Green && c.state(t, 1, 3.0) == LightState::Green));
        }
    }

    fn drive(expert: &mut Expert, ego: &mut Bicycle, ticks: usize, sit: impl Fn(&Bicycle, f64) -> Situation) -> Vec<(f64, Bicycle)> {
        let mut log = vec![];
        for i in 0..ticks {
            let t = i as f64 * 0.05;
            let c = expert.step(ego, &sit(ego, t));
            ego.step(c.throttle, c.brake, c.steer, 0.05);
            log.push((t, *ego));
            if expert.done() {
                break;
            }
        }
        log
    }

    #[test]
    fn expert_completes_a_route_on_its_lane() {
        let town = Town::generate(TownConfig { seed: 1, ..Default::default() });
        let j = town.random_route(7, 3);
        let route = town.lane_route(&j);
        let junctions: Vec<[f64; 2]> = j.iter().map(|&n| town.nodes[n]).collect();
        let yaw = (route[1][1] - route[0][1]).atan2(route[1][0] - route[0][0]);
        let mut ego = Bicycle { x: route[0][0], y: route[0][1], yaw, v: 0.0, backward: false };
        let mut ex = Expert::new(ExpertConfig::default(), route.clone(), junctions);
        let log = drive(&mut ex, &mut ego, 20 * 200, |_, _| Situation::default());
        assert!(ex.done(), "route completed in {} s", log.len() as f64 * 0.05);
        let worst = log.iter().map(|(_, b)| route.iter().map(|p| (p[0] - b.x).hypot(p[1] - b.y)).fold(f64::MAX, f64::min)).fold(0.0, f64::max);
        assert!(worst < 1.5, "stays within {worst:.2} m of the lane centre");
        let vmax = log.iter().map(|(_, b)| b.v).fold(0.0, f64::max);
        assert!(vmax > 7.0 && vmax < 8.6, "cruises at about 8 m/s (max {vmax:.2})");
    }

    #[test]
    fn expert_stops_at_red_and_keeps_its_distance() {
        // Straight road along x.
        let route: Vec<[f64; 2]> = (0..400).map(|i| [i as f64, 0.0]).collect();
        let mut ego = Bicycle { x: 0.0, y: 0.0, yaw: 0.0, v: 8.0, backward: false };
        let mut ex = Expert::new(ExpertConfig::default(), route.clone(), vec![]);
        // Red light with its stop line at x = 60 until t = 20 s.
        let log = drive(&mut ex, &mut ego, 20 * 30, |b, t| Situation { red_light_in: (t < 20.0 && b.x < 60.0).then(|| 60.0 - b.x - 2.0), ..Default::default() });
        let at_15 = log.iter().find(|(t, _)| *t >= 15.0).unwrap().1;
        assert!(at_15.v < 0.1 && at_15.x < 60.0 && at_15.x > 50.0, "stopped before the line: {at_15:?}");
        assert!(log.last().unwrap().1.x > 100.0, "drives on after green");
        // A leader at 5 m/s: the gap settles near the IDM equilibrium s0 + v·T and never closes below s0.
        let mut ego = Bicycle { x: 0.0, y: 0.0, yaw: 0.0, v: 8.0, backward: false };
        let mut ex = Expert::new(ExpertConfig::default(), route, vec![]);
        let lead0 = 40.0;
        let log = drive(&mut ex, &mut ego, 20 * 40, |b, t| Situation { leader: Some((lead0 + 5.0 * t - b.x - 4.5, 5.0)), ..Default::default() });
        let gaps: Vec<f64> = log.iter().map(|(t, b)| lead0 + 5.0 * t - b.x - 4.5).collect();
        assert!(gaps.iter().all(|&g| g > 4.0), "never closer than the standstill gap");
        let g_end = *gaps.last().unwrap();
        assert!(g_end > 8.0 && g_end < 16.0, "settles near s0 + v·T ≈ 10 m (got {g_end:.1})");
    }
}
