//! TF++'s agent-level creep override (`tfpp.md` §6, "Agent-level overrides"): a car that has stood still for
//! `stuck_threshold` = 1100 ticks (55 s at 20 Hz) drives on for `creep_duration` = 20 ticks (1 s) with throttle
//! ≥ 0.4 and the brake released, unless LiDAR points fill the safety box just ahead of the bumper. It gets a model
//! that learned "a standing car keeps standing" (the inertia problem of speed-conditioned planners) moving again.
//! Time comes from the sensor stamps, so it runs the same at 20 Hz in the node and at any inference rate in `sim`.
//!
//! TF++ has no way back from a contact: a car that has driven into a parked car or a wall is held there (its
//! throttle pushes against what it touched), and a creep is cancelled by the very obstacle that holds it. So the car
//! stands until the route times out. The back-off is this module's addition: a car that applies throttle and does
//! not move for `pinned_s`, or whose creep is blocked by points ahead, reverses for `back_off_s` at
//! `back_off_throttle` (carla_msgs' `reverse`), unless LiDAR points fill the mirrored box behind it. It steers away
//! from the target point's side, so that the nose swings towards it, as a driver makes a three-point turn. Then the
//! planner has room to steer round what it hit.
use super::pid::VehicleControl;
use serde::{Deserialize, Serialize};

/// TF++'s standing-still speed (m/s): its stuck detector counts the ticks below it.
pub const TFPP_STILL_SPEED: f64 = 0.1;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CreepConfig {
    pub enabled: bool,
    /// Seconds below `still_speed` before creeping (TF++: 1100 ticks / 20 Hz).
    pub stuck_s: f64,
    /// How long one creep lasts (TF++: 20 ticks / 20 Hz).
    pub duration_s: f64,
    /// Throttle floor while creeping (TF++: 0.4).
    pub throttle: f64,
    /// Speed (m/s) below which the car counts as standing (TF++: 0.1).
    pub still_speed: f64,
    /// Distance (m) the car must cover before a standstill's clock restarts. TF++ (0) restarts it on any frame
    /// above `still_speed`, so a planner that inches forward a few centimetres every few seconds is never "stuck"
    /// and never creeps; with 1 m such a crawl counts as standing.
    pub reset_m: f64,
    /// Seconds of throttle without moving before backing off: the car is held by something it drove into. 0 = never
    /// (TF++).
    pub pinned_s: f64,
    /// How long one back-off reverses (s); 0 = never back off (TF++: a creep blocked by points ahead is cancelled).
    pub back_off_s: f64,
    /// Throttle while backing off, in reverse.
    pub back_off_throttle: f64,
}

impl Default for CreepConfig {
    fn default() -> Self {
        Self { enabled: true, stuck_s: 55.0, duration_s: 1.0, throttle: 0.4, still_speed: TFPP_STILL_SPEED, reset_m: 0.0, pinned_s: 2.0, back_off_s: 2.0, back_off_throttle: 0.3 }
    }
}

impl CreepConfig {
    /// TF++'s creep after `stuck_s` seconds standing still; 0 (or less) turns it off.
    pub fn after(stuck_s: f64) -> Self {
        Self { enabled: stuck_s > 0.0, stuck_s, ..Default::default() }
    }

    /// TF++'s creep alone, without the back-off.
    pub fn tfpp(stuck_s: f64) -> Self {
        Self { pinned_s: 0.0, back_off_s: 0.0, ..Self::after(stuck_s) }
    }
}

/// What the creep rule did to this frame's control.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Override {
    #[default]
    None,
    /// TF++'s creep: throttle, brake released.
    Creep,
    /// Reversing away from what holds the car.
    BackOff,
}

impl Override {
    pub fn name(self) -> &'static str {
        match self {
            Self::None => "none",
            Self::Creep => "creep",
            Self::BackOff => "back_off",
        }
    }
}

/// The Twist's speed while backing off (m/s, negative linear.x): what the back-off's throttle reaches on a flat
/// road in about a second.
pub const BACK_OFF_TWIST_MPS: f64 = 1.0;

/// What the creep rule sees besides the speed: LiDAR points in its boxes, and where the plan points.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Surroundings {
    pub ahead: usize,
    pub behind: usize,
    /// Bearing of the target point (rad, CARLA sign: positive to the right): where the route goes, also when the
    /// plan that drove into the obstacle points straight at it.
    pub target_bearing: f64,
}

/// Below this speed (m/s) a car with the throttle on counts as held. Higher than the standstill speed: a car held
/// against an obstacle reads a few centimetres per second (the sim's first tick of each push; CARLA's contact
/// jitter), while a free car with the PID's throttle passes it within a fraction of a second.
pub const PINNED_SPEED: f64 = 0.25;
/// Steer while backing off, away from the target point's side, so that the nose swings towards it (a three-point
/// turn); straight when the target lies within [`BACK_OFF_STRAIGHT_RAD`] of ahead.
pub const BACK_OFF_STEER: f64 = 0.7;
pub const BACK_OFF_STRAIGHT_RAD: f64 = 0.175;

#[derive(Debug, Clone, Default)]
pub struct Creep {
    pub cfg: CreepConfig,
    still_since: Option<f64>,
    creep_until: Option<f64>,
    /// Distance covered since the standstill began (m, integrated from the speeds) and the last frame's stamp.
    moved_m: f64,
    last_s: Option<f64>,
    /// Since when the controller has applied throttle without the car moving.
    pushing_since: Option<f64>,
    /// When the back-off under way began, and its steer.
    backing_since: Option<f64>,
    backing_steer: f64,
}

impl Creep {
    pub fn new(cfg: CreepConfig) -> Self {
        Self { cfg, ..Default::default() }
    }

    /// Override `control` at sensor time `now_s` if the car is due to creep or to back off.
    pub fn apply(&mut self, now_s: f64, speed: f64, points: Surroundings, control: &mut VehicleControl) -> Override {
        if !self.cfg.enabled {
            return Override::None;
        }
        let before = |t: Option<f64>| t.is_some_and(|t| now_s < t);
        if before(self.still_since) || before(self.backing_since) || self.creep_until.is_some_and(|t| now_s < t - self.cfg.duration_s) {
            *self = Self::new(self.cfg); // time went backwards (a replayed bag): start over
        }
        // A gap in the input is not distance covered: count at most one second per frame.
        let dt = self.last_s.map_or(0.0, |t| (now_s - t).min(1.0));
        self.last_s = Some(now_s);
        if let Some(since) = self.backing_since {
            // Stamps are sums of float periods: a microsecond short of the span is the span.
            if now_s - since < self.cfg.back_off_s - 1e-6 && points.behind == 0 {
                *control = VehicleControl { steer: self.backing_steer, throttle: self.cfg.back_off_throttle, brake: 0.0, reverse: true };
                return Override::BackOff;
            }
            // Over, or something behind: stop, and let the planner go on from a fresh standstill.
            self.backing_since = None;
            (self.still_since, self.moved_m, self.pushing_since) = (Some(now_s), 0.0, None);
            *control = VehicleControl { brake: 1.0, throttle: 0.0, ..*control };
            return Override::BackOff;
        }
        let can_back_off = self.cfg.back_off_s > 0.0;
        let pushing = control.throttle > 0.0 && control.brake == 0.0 && speed < PINNED_SPEED;
        let pushed_s = if pushing { now_s - *self.pushing_since.get_or_insert(now_s) } else { 0.0 };
        if !pushing {
            self.pushing_since = None;
        }
        if can_back_off && self.cfg.pinned_s > 0.0 && pushed_s > self.cfg.pinned_s {
            return self.back_off(now_s, points, control);
        }
        if speed < self.cfg.still_speed {
            let since = *self.still_since.get_or_insert(now_s);
            if self.creep_until.is_none() && now_s - since > self.cfg.stuck_s {
                if points.ahead > 0 && can_back_off {
                    return self.back_off(now_s, points, control);
                }
                self.creep_until = Some(now_s + self.cfg.duration_s);
                (self.still_since, self.moved_m) = (None, 0.0);
            }
        } else {
            self.moved_m += speed * dt;
            if self.moved_m >= self.cfg.reset_m {
                (self.still_since, self.moved_m) = (None, 0.0);
            }
        }
        match self.creep_until {
            Some(end) if now_s < end && points.ahead == 0 => {
                control.throttle = control.throttle.max(self.cfg.throttle);
                control.brake = 0.0;
                Override::Creep
            }
            Some(_) => {
                self.creep_until = None; // over, or something right ahead
                Override::None
            }
            None => Override::None,
        }
    }

    fn back_off(&mut self, now_s: f64, points: Surroundings, control: &mut VehicleControl) -> Override {
        (self.pushing_since, self.creep_until, self.still_since) = (None, None, None);
        self.backing_since = Some(now_s);
        self.backing_steer = if points.target_bearing.abs() < BACK_OFF_STRAIGHT_RAD { 0.0 } else { -BACK_OFF_STEER.copysign(points.target_bearing) };
        self.apply(now_s, 0.0, points, control)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const CLEAR: Surroundings = Surroundings { ahead: 0, behind: 0, target_bearing: 0.0 };
    const AHEAD: Surroundings = Surroundings { ahead: 3, behind: 0, target_bearing: 0.0 };

    fn braking() -> VehicleControl {
        VehicleControl { steer: 0.1, throttle: 0.0, brake: 1.0, reverse: false }
    }

    fn pushing() -> VehicleControl {
        VehicleControl { steer: -0.2, throttle: 0.5, brake: 0.0, reverse: false }
    }

    fn creeps(c: &mut Creep, t: f64, speed: f64, points: Surroundings, u: &mut VehicleControl) -> bool {
        c.apply(t, speed, points, u) == Override::Creep
    }

    #[test]
    fn creeps_for_one_second_after_55_seconds_standing() {
        for cfg in [CreepConfig::default(), CreepConfig::tfpp(55.0)] {
            let mut c = Creep::new(cfg);
            // 120 s of 20 Hz ticks standing still (braking): record the ticks that creep.
            let mut creeping = vec![];
            for k in 0..=2400 {
                let mut u = braking();
                if creeps(&mut c, k as f64 * 0.05, 0.0, CLEAR, &mut u) {
                    assert_eq!((u.throttle, u.brake, u.steer, u.reverse), (0.4, 0.0, 0.1, false));
                    creeping.push(k);
                }
            }
            // Ticks 1101..=1120 creep (still for > 1100 ticks, then 20 ticks); the counter restarts after.
            assert_eq!(creeping.first(), Some(&1101));
            assert_eq!(creeping.iter().take_while(|&&k| k <= 1120).count(), 20);
            assert!(!creeping.contains(&1121));
        }
    }

    #[test]
    fn moving_resets_and_an_obstacle_cancels() {
        let mut c = Creep::new(CreepConfig::tfpp(55.0));
        let mut u = braking();
        assert!(!creeps(&mut c, 0.0, 0.0, CLEAR, &mut u));
        assert!(!creeps(&mut c, 50.0, 0.5, CLEAR, &mut u), "moving resets the clock");
        assert!(!creeps(&mut c, 100.0, 0.0, CLEAR, &mut u));
        assert!(creeps(&mut c, 155.5, 0.0, CLEAR, &mut u), "55.5 s after standing again");
        let mut u = braking();
        assert!(!creeps(&mut c, 155.6, 0.0, AHEAD, &mut u), "points in the safety box stop it");
        assert_eq!(u, braking());
        let mut off = Creep::new(CreepConfig { enabled: false, ..Default::default() });
        assert_eq!(off.apply(0.0, 0.0, CLEAR, &mut pushing()), Override::None);
        assert_eq!(off.apply(1000.0, 0.0, CLEAR, &mut pushing()), Override::None);
        // TF++ alone: a car held at standstill with the throttle on stays there, however long.
        let mut tfpp = Creep::new(CreepConfig::tfpp(55.0));
        assert!((0..2400).all(|k| tfpp.apply(k as f64 * 0.05, 0.0, AHEAD, &mut pushing()) == Override::None));
    }

    /// 20 Hz ticks from t = 0 at `speed`: what the rule makes of the controller's `control` each tick.
    fn ticks_at(speed: f64, cfg: CreepConfig, n: usize, points: impl Fn(usize) -> Surroundings, control: VehicleControl) -> Vec<(Override, VehicleControl)> {
        let mut c = Creep::new(cfg);
        (0..n)
            .map(|k| {
                let mut u = control;
                (c.apply(k as f64 * 0.05, speed, points(k), &mut u), u)
            })
            .collect()
    }

    fn ticks(cfg: CreepConfig, n: usize, points: impl Fn(usize) -> Surroundings, control: VehicleControl) -> Vec<(Override, VehicleControl)> {
        ticks_at(0.0, cfg, n, points, control)
    }

    #[test]
    fn a_car_held_by_what_it_hit_backs_off() {
        // Throttle on, no motion (the sim and CARLA hold a car against what it drove into): after 2 s of that, 2 s
        // in reverse with the wheels straight, then one braking tick, then the controller again.
        let out = ticks(CreepConfig::default(), 200, |_| AHEAD, pushing());
        let first = out.iter().position(|o| o.0 == Override::BackOff).unwrap();
        assert_eq!(first, 41, "the first tick more than 2 s after the push began");
        let back = VehicleControl { steer: 0.0, throttle: 0.3, brake: 0.0, reverse: true };
        assert!(out[41..81].iter().all(|o| o == &(Override::BackOff, back)), "40 ticks = 2 s in reverse");
        assert_eq!(out[81], (Override::BackOff, VehicleControl { brake: 1.0, throttle: 0.0, ..pushing() }), "then it stops");
        assert_eq!(out[82], (Override::None, pushing()), "and the planner drives again");
        // Still held: the next back-off 2 s later.
        assert_eq!(out.iter().skip(82).position(|o| o.0 == Override::BackOff).map(|i| i + 82), Some(82 + 41));
        // A braking car (standing behind a leader, at a light) never backs off before the creep is due.
        assert!(ticks(CreepConfig::default(), 1100, |_| AHEAD, braking()).iter().all(|o| o.0 == Override::None));
        // Held reads a few cm/s (the sim's first tick of each push): still held. A car that rolls at 0.3 m/s is not.
        assert_eq!(ticks_at(0.11, CreepConfig::default(), 200, |_| AHEAD, pushing()).iter().position(|o| o.0 == Override::BackOff), Some(41));
        assert!(ticks_at(0.3, CreepConfig::default(), 200, |_| AHEAD, pushing()).iter().all(|o| o.0 == Override::None));
        // The wheels turn away from the target's side (CARLA sign, positive right), straight within 10°.
        for (bearing, steer) in [(0.5, -0.7), (-0.5, 0.7), (0.1, 0.0), (-0.1, 0.0)] {
            let out = ticks(CreepConfig::default(), 60, |_| Surroundings { target_bearing: bearing, ..AHEAD }, pushing());
            assert_eq!(out[45].1, VehicleControl { steer, ..back }, "target at {bearing} rad");
        }
    }

    #[test]
    fn a_blocked_creep_backs_off_and_something_behind_stops_it() {
        // Standing 55 s with something right ahead: TF++ cancels its creep, the default backs off instead.
        let out = ticks(CreepConfig::default(), 1200, |_| AHEAD, braking());
        assert_eq!(out.iter().position(|o| o.0 != Override::None), Some(1101));
        assert!(out[1101..1141].iter().all(|o| o.0 == Override::BackOff && o.1.reverse));
        assert!(ticks(CreepConfig::tfpp(55.0), 1200, |_| AHEAD, braking()).iter().all(|o| o.0 == Override::None));
        // Points behind the car end a back-off at once, with a brake.
        let out = ticks(CreepConfig::default(), 120, |k| Surroundings { behind: usize::from(k >= 50), ..AHEAD }, pushing());
        assert!(out[41..50].iter().all(|o| o.1.reverse));
        assert_eq!(out[50], (Override::BackOff, VehicleControl { brake: 1.0, throttle: 0.0, ..pushing() }));
        assert!(out[51..].iter().all(|o| !o.1.reverse));
    }

    /// 20 Hz ticks: 4.9 s standing, then 0.1 s at 0.2 m/s (2 cm), over and over; the ticks that creep.
    fn crawl(cfg: CreepConfig) -> Vec<usize> {
        let mut c = Creep::new(cfg);
        (0..=2400).filter(|k| creeps(&mut c, *k as f64 * 0.05, if k % 100 >= 98 { 0.2 } else { 0.0 }, CLEAR, &mut braking())).collect()
    }

    #[test]
    fn a_crawl_is_standing_only_with_a_reset_distance() {
        // TF++: each 2 cm roll restarts the clock, so 120 s of crawling never creeps.
        assert!(crawl(CreepConfig::default()).is_empty());
        // reset_m 1: 2 cm per 5 s is 48 cm in 120 s, so the clock runs from tick 0 and the creep starts as in
        // TF++'s standstill, on the first standing tick after 55 s (tick 1101 is standing), for 20 ticks.
        let c = crawl(CreepConfig { reset_m: 1.0, ..Default::default() });
        assert_eq!(c.first(), Some(&1101));
        assert_eq!(c.iter().take_while(|&&k| k <= 1120).count(), 20);
        // A car that drives on (5 m/s for 0.3 s = 1.5 m) after 50 s restarts the clock even with reset_m 1: the
        // creep comes 55 s after the roll (ticks 1006.. stand, so the first creeping tick is 1006 + 1100, or + 1101
        // where the float stamps put exactly 55 s on the near side).
        let mut c = Creep::new(CreepConfig { reset_m: 1.0, ..Default::default() });
        let first = (0..=3000).find(|k| creeps(&mut c, *k as f64 * 0.05, if (1000..1006).contains(k) { 5.0 } else { 0.0 }, CLEAR, &mut braking()));
        assert!(matches!(first, Some(2106..=2107)), "{first:?}");
    }
}
