//! TF++'s agent-level creep override (`tfpp.md` §6, "Agent-level overrides"): a car that has stood still for
//! `stuck_threshold` = 1100 ticks (55 s at 20 Hz) drives on for `creep_duration` = 20 ticks (1 s) with throttle
//! ≥ 0.4 and the brake released, unless LiDAR points fill the safety box just ahead of the bumper. It gets a model
//! that learned "a standing car keeps standing" (the inertia problem of speed-conditioned planners) moving again.
//! Time comes from the sensor stamps, so it runs the same at 20 Hz in the node and at any inference rate in `sim`.
use super::VehicleControl;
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
}

impl Default for CreepConfig {
    fn default() -> Self {
        Self { enabled: true, stuck_s: 55.0, duration_s: 1.0, throttle: 0.4, still_speed: TFPP_STILL_SPEED, reset_m: 0.0 }
    }
}

impl CreepConfig {
    /// TF++'s creep after `stuck_s` seconds standing still; 0 (or less) turns it off.
    pub fn after(stuck_s: f64) -> Self {
        Self { enabled: stuck_s > 0.0, stuck_s, ..Default::default() }
    }
}

/// TF++'s creep safety box in `base_link` (x ∈ (2.45, 4.95), |y| < 0.85, z ∈ (0.5, 1.5)): a point here cancels a creep.
pub fn in_safety_box(x: f32, y: f32, z: f32) -> bool {
    x > 2.45 && x < 4.95 && y.abs() < 0.85 && z > 0.5 && z < 1.5
}

#[derive(Debug, Clone, Default)]
pub struct Creep {
    pub cfg: CreepConfig,
    still_since: Option<f64>,
    creep_until: Option<f64>,
    /// Distance covered since the standstill began (m, integrated from the speeds) and the last frame's stamp.
    moved_m: f64,
    last_s: Option<f64>,
}

impl Creep {
    pub fn new(cfg: CreepConfig) -> Self {
        Self { cfg, ..Default::default() }
    }

    /// Override `control` at sensor time `now_s` if the car is due to creep; true while it creeps.
    pub fn apply(&mut self, now_s: f64, speed: f64, safety_box_points: usize, control: &mut VehicleControl) -> bool {
        if !self.cfg.enabled {
            return false;
        }
        if self.still_since.is_some_and(|t| now_s < t) || self.creep_until.is_some_and(|t| now_s < t - self.cfg.duration_s) {
            *self = Self::new(self.cfg); // time went backwards (a replayed bag): start over
        }
        // A gap in the input is not distance covered: count at most one second per frame.
        let dt = self.last_s.map_or(0.0, |t| (now_s - t).min(1.0));
        self.last_s = Some(now_s);
        if speed < self.cfg.still_speed {
            let since = *self.still_since.get_or_insert(now_s);
            if self.creep_until.is_none() && now_s - since > self.cfg.stuck_s {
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
            Some(end) if now_s < end && safety_box_points == 0 => {
                control.throttle = control.throttle.max(self.cfg.throttle);
                control.brake = 0.0;
                true
            }
            Some(_) => {
                self.creep_until = None; // over, or something right ahead
                false
            }
            None => false,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn braking() -> VehicleControl {
        VehicleControl { steer: 0.1, throttle: 0.0, brake: 1.0 }
    }

    #[test]
    fn creeps_for_one_second_after_55_seconds_standing() {
        let mut c = Creep::new(CreepConfig::default());
        // 120 s of 20 Hz ticks standing still (braking): record the ticks that creep.
        let mut creeping = vec![];
        for k in 0..=2400 {
            let mut u = braking();
            if c.apply(k as f64 * 0.05, 0.0, 0, &mut u) {
                assert_eq!((u.throttle, u.brake, u.steer), (0.4, 0.0, 0.1));
                creeping.push(k);
            }
        }
        // Ticks 1101..=1120 creep (still for > 1100 ticks, then 20 ticks); the counter restarts after.
        assert_eq!(creeping.first(), Some(&1101));
        assert_eq!(creeping.iter().take_while(|&&k| k <= 1120).count(), 20);
        assert!(!creeping.contains(&1121));
    }

    #[test]
    fn moving_resets_and_an_obstacle_cancels() {
        let mut c = Creep::new(CreepConfig::default());
        let mut u = braking();
        assert!(!c.apply(0.0, 0.0, 0, &mut u));
        assert!(!c.apply(50.0, 0.5, 0, &mut u), "moving resets the clock");
        assert!(!c.apply(100.0, 0.0, 0, &mut u));
        assert!(c.apply(155.5, 0.0, 0, &mut u), "55.5 s after standing again");
        let mut u = braking();
        assert!(!c.apply(155.6, 0.0, 3, &mut u), "points in the safety box stop it");
        assert_eq!(u, braking());
        assert!(in_safety_box(3.0, 0.5, 1.0) && !in_safety_box(3.0, 1.0, 1.0) && !in_safety_box(6.0, 0.0, 1.0) && !in_safety_box(3.0, 0.0, 0.2));
        let mut off = Creep::new(CreepConfig { enabled: false, ..Default::default() });
        assert!(!off.apply(0.0, 0.0, 0, &mut u) && !off.apply(1000.0, 0.0, 0, &mut u));
    }

    /// 20 Hz ticks: 4.9 s standing, then 0.1 s at 0.2 m/s (2 cm), over and over; the ticks that creep.
    fn crawl(cfg: CreepConfig) -> Vec<usize> {
        let mut c = Creep::new(cfg);
        (0..=2400).filter(|k| c.apply(*k as f64 * 0.05, if k % 100 >= 98 { 0.2 } else { 0.0 }, 0, &mut braking())).collect()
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
        let first = (0..=3000).find(|k| c.apply(*k as f64 * 0.05, if (1000..1006).contains(k) { 5.0 } else { 0.0 }, 0, &mut braking()));
        assert!(matches!(first, Some(2106..=2107)), "{first:?}");
    }
}
