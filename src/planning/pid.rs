//! TF++ WP's PID controller (`LidarCenterNet.control_pid`, `t_u.PIDController`), constants from `tfpp.md` §6.
use super::trajectory::{aim_index, AimRule, Trajectory};
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

/// TF++ `PIDController`: a window of n errors pre-filled with zeros; integral = window **mean**, derivative =
/// last − previous, no dt (it runs once per 20 Hz tick).
#[derive(Debug, Clone)]
pub struct Pid {
    kp: f64,
    ki: f64,
    kd: f64,
    window: VecDeque<f64>,
}

impl Pid {
    pub fn new(kp: f64, ki: f64, kd: f64, n: usize) -> Self {
        Self { kp, ki, kd, window: std::iter::repeat_n(0.0, n.max(2)).collect() }
    }

    pub fn step(&mut self, error: f64) -> f64 {
        self.window.pop_front();
        self.window.push_back(error);
        let n = self.window.len();
        let integral = self.window.iter().sum::<f64>() / n as f64;
        let derivative = self.window[n - 1] - self.window[n - 2];
        self.kp * error + self.ki * integral + self.kd * derivative
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControllerConfig {
    pub turn_kp: f64,
    pub turn_ki: f64,
    pub turn_kd: f64,
    pub turn_n: usize,
    pub speed_kp: f64,
    pub speed_ki: f64,
    pub speed_kd: f64,
    pub speed_n: usize,
    /// Aim distance (m) when the desired speed is ≥ `aim_distance_threshold`.
    pub aim_distance_fast: f64,
    /// Aim distance (m) below the threshold.
    pub aim_distance_slow: f64,
    /// m/s, compared with the desired speed.
    pub aim_distance_threshold: f64,
    /// Brake if the desired speed is below this (m/s).
    pub brake_speed: f64,
    /// Brake if speed / desired speed exceeds this.
    pub brake_ratio: f64,
    /// The speed error fed to the PID is clipped to [0, clip_delta] (m/s).
    pub clip_delta: f64,
    pub clip_throttle: f64,
    /// Which waypoint the steering aims at. TF++'s controller uses the first one beyond the aim distance.
    pub aim_rule: AimRule,
}

impl Default for ControllerConfig {
    fn default() -> Self {
        Self {
            turn_kp: 1.25,
            turn_ki: 0.75,
            turn_kd: 0.3,
            turn_n: 20,
            speed_kp: 5.0,
            speed_ki: 0.5,
            speed_kd: 1.0,
            speed_n: 20,
            aim_distance_fast: 3.0,
            aim_distance_slow: 2.25,
            aim_distance_threshold: 5.5,
            brake_speed: 0.4,
            brake_ratio: 1.1,
            clip_delta: 0.25,
            clip_throttle: 0.75,
            aim_rule: AimRule::FirstBeyond,
        }
    }
}

impl ControllerConfig {
    /// TF++: 2.25 m below 5.5 m/s desired speed, 3.0 m at or above.
    pub fn aim_distance(&self, desired_speed: f64) -> f64 {
        if desired_speed < self.aim_distance_threshold {
            self.aim_distance_slow
        } else {
            self.aim_distance_fast
        }
    }
}

/// `carla_msgs/CarlaEgoVehicleControl` semantics: steer in [−1, 1], positive = right (CARLA convention).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct VehicleControl {
    pub steer: f64,
    pub throttle: f64,
    pub brake: f64,
    /// Reverse gear (the creep rule's back-off only).
    pub reverse: bool,
}

#[derive(Debug, Clone)]
pub struct Controller {
    pub cfg: ControllerConfig,
    turn: Pid,
    speed: Pid,
}

/// What the controller computed, with the aim point it steered at (CARLA ego frame).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControlOutput {
    pub control: VehicleControl,
    pub brake: bool,
    pub aim_index: usize,
    pub aim_point: [f32; 2],
}

impl Controller {
    pub fn new(cfg: ControllerConfig) -> Self {
        Self { turn: Pid::new(cfg.turn_kp, cfg.turn_ki, cfg.turn_kd, cfg.turn_n), speed: Pid::new(cfg.speed_kp, cfg.speed_ki, cfg.speed_kd, cfg.speed_n), cfg }
    }

    /// One 20 Hz control step for the chosen waypoints (CARLA ego frame), the measured speed (m/s) and the desired
    /// speed (m/s; Algorithm 1's value, possibly overridden to 0 by the safety rule).
    pub fn step(&mut self, wps: &Trajectory, speed: f64, desired_speed: f64) -> ControlOutput {
        let c = &self.cfg;
        let brake = desired_speed < c.brake_speed || (desired_speed > 0.0 && speed / desired_speed > c.brake_ratio);
        let delta = (desired_speed - speed).clamp(0.0, c.clip_delta);
        let mut throttle = self.speed.step(delta).clamp(0.0, c.clip_throttle);
        if brake {
            throttle = 0.0; // the PID was still stepped, as in TF++
        }
        let aim_dist = c.aim_distance(desired_speed);
        let idx = aim_index(wps, c.aim_rule, aim_dist);
        let aim = wps[idx];
        let mut angle = (aim[1] as f64).atan2(aim[0] as f64).to_degrees() / 90.0;
        if speed < 0.01 || brake {
            angle = 0.0; // still enters the PID window
        }
        let steer = self.turn.step(angle).clamp(-1.0, 1.0);
        ControlOutput { control: VehicleControl { steer, throttle, brake: if brake { 1.0 } else { 0.0 }, reverse: false }, brake, aim_index: idx, aim_point: aim }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pid_window_mean_and_derivative() {
        // kp=1, ki=2, kd=3, n=4: window starts [0,0,0,0].
        let mut pid = Pid::new(1.0, 2.0, 3.0, 4);
        // e=1: window [0,0,0,1], mean 0.25, d = 1 → 1 + 0.5 + 3 = 4.5
        assert!((pid.step(1.0) - 4.5).abs() < 1e-12);
        // e=2: window [0,0,1,2], mean 0.75, d = 1 → 2 + 1.5 + 3 = 6.5
        assert!((pid.step(2.0) - 6.5).abs() < 1e-12);
        // e=−1: window [0,1,2,−1], mean 0.5, d = −3 → −1 + 1 − 9 = −9
        assert!((pid.step(-1.0) + 9.0).abs() < 1e-12);
        pid.step(0.0);
        // window now [2,−1,0,4] after e=4: mean 1.25, d = 4 → 4 + 2.5 + 12 = 18.5
        assert!((pid.step(4.0) - 18.5).abs() < 1e-12);
    }

    /// Straight waypoints at `v` m/s, 0.25 s apart, bending right by `lat` per step.
    fn traj(v: f32, lat: f32) -> Trajectory {
        std::array::from_fn(|i| [v * 0.25 * (i + 1) as f32, lat * (i + 1) as f32])
    }

    #[test]
    fn throttle_clipping_and_first_step_values() {
        let mut c = Controller::new(ControllerConfig::default());
        // desired = ‖wp1 − wp3‖·2 = (0.5·8 − ... ) for v = 8: wp1.x = 4, wp3.x = 8 → 4·2 = 8 m/s.
        let out = c.step(&traj(8.0, 0.0), 2.0, 8.0);
        // delta = clip(6, 0, 0.25) = 0.25. Speed PID first step: 5·0.25 + 0.5·(0.25/20) + 1·0.25 = 1.50625 → 0.75.
        assert_eq!(out.control.throttle, 0.75);
        assert_eq!(out.control.brake, 0.0);
        assert_eq!(out.control.steer, 0.0);
        // Small delta: speed 7.9 → delta 0.1; window has [..., 0.25, 0.1]:
        // 5·0.1 + 0.5·(0.35/20) + 1·(0.1 − 0.25) = 0.5 + 0.00875 − 0.15 = 0.35875
        let out = c.step(&traj(8.0, 0.0), 7.9, 8.0);
        assert!((out.control.throttle - 0.35875).abs() < 1e-12, "{}", out.control.throttle);
    }

    #[test]
    fn brake_rules() {
        let cfg = ControllerConfig::default();
        // Desired below 0.4 m/s → brake, no throttle, no steer.
        let out = Controller::new(cfg.clone()).step(&traj(1.0, 0.5), 0.0, 0.3);
        assert!(out.brake);
        assert_eq!((out.control.throttle, out.control.brake, out.control.steer), (0.0, 1.0, 0.0));
        // Too fast: 5.6 / 5.0 = 1.12 > 1.1 → brake.
        assert!(Controller::new(cfg.clone()).step(&traj(5.0, 0.0), 5.6, 5.0).brake);
        // 5.4 / 5.0 = 1.08 → no brake, and delta clipped at 0 → throttle 0 from the PID itself.
        let out = Controller::new(cfg.clone()).step(&traj(5.0, 0.0), 5.4, 5.0);
        assert!(!out.brake);
        assert_eq!(out.control.throttle, 0.0);
        // Safety rule override: desired 0 → brake even when the trajectory says go.
        assert!(Controller::new(cfg).step(&traj(8.0, 0.0), 3.0, 0.0).brake);
    }

    #[test]
    fn steering_sign_and_aim_point() {
        // 4 m/s, 0.3 m right per step: desired 4 < 5.5 → aim distance 2.25. Distances: wp0 ≈ 1.04, wp1 ≈ 2.09,
        // wp2 ≈ 3.13 → first ≥ 2.25 is wp2 = (3.0, 0.9). angle = atan2(0.9, 3)/90° = 16.699°/90 = 0.18555.
        let mut c = Controller::new(ControllerConfig::default());
        let out = c.step(&traj(4.0, 0.3), 4.0, 4.0);
        assert_eq!(out.aim_index, 2);
        let angle = 0.9f64.atan2(3.0).to_degrees() / 90.0;
        // Turn PID first step: 1.25·a + 0.75·a/20 + 0.3·a
        let want = 1.25 * angle + 0.75 * angle / 20.0 + 0.3 * angle;
        assert!((out.control.steer - want).abs() < 1e-6, "{} vs {want}", out.control.steer);
        assert!(out.control.steer > 0.0, "target to the right (CARLA +y) steers right");
    }
}
