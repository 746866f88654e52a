//! TF++'s agent-level creep override (`tfpp.md` §6, "Agent-level overrides"): a car that has stood still for
//! `stuck_threshold` = 1100 ticks (55 s at 20 Hz) drives on for `creep_duration` = 20 ticks (1 s) with throttle
//! ≥ 0.4 and the brake released, unless LiDAR points fill the safety box just ahead of the bumper. It gets a model
//! that learned "a standing car keeps standing" (the inertia problem of speed-conditioned planners) moving again.
//! Time comes from the sensor stamps, so it runs the same at 20 Hz in the node and at any inference rate in `sim`.
use super::VehicleControl;
use serde::{Deserialize, Serialize};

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
}

impl Default for CreepConfig {
    fn default() -> Self {
        Self { enabled: true, stuck_s: 55.0, duration_s: 1.0, throttle: 0.4, still_speed: 0.1 }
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
        if speed < self.cfg.still_speed {
            let since = *self.still_since.get_or_insert(now_s);
            if self.creep_until.is_none() && now_s - since > self.cfg.stuck_s {
                self.creep_until = Some(now_s + self.cfg.duration_s);
                self.still_since = None;
            }
        } else {
            self.still_since = None;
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
}
