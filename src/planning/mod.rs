//! From N candidate trajectories to one plan: Algorithm 1 (speed, yaw, σ²_s, σ²_y), the measures beyond the paper,
//! the safety rule, candidate selection, the TF++ PID controller and a Twist.
//!
//! Plain arrays only (no tch, no ROS). Trajectories are in the CARLA ego frame (x forward, y right), as the model
//! produces them; the Twist is converted to REP-103 here because it is a ROS-facing quantity.
pub mod creep;
pub mod pid;
pub mod route;
pub mod trajectory;
pub mod uncertainty;

pub use creep::{Creep, CreepConfig, Override};
pub use pid::{ControlOutput, Controller, ControllerConfig, VehicleControl};
pub use route::{route_target, Commands, RoadOption};
pub use trajectory::*;
pub use uncertainty::Uncertainty;

use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

/// Algorithm 1, lines 5–7: yaw (degrees, CARLA sign: positive = right) towards the aim waypoint, with maxdist the
/// TF++ aim distance for this candidate's own speed.
pub fn candidate_yaw_deg(t: &Trajectory, rule: AimRule, ctl: &ControllerConfig) -> f64 {
    let aim = t[aim_index(t, rule, ctl.aim_distance(candidate_speed(t)))];
    (aim[1] as f64).atan2(aim[0] as f64).to_degrees()
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Selection {
    /// Pick a candidate uniformly at random (the paper's choice).
    Random,
    /// The candidate with the smallest summed L2 distance to all others.
    Medoid,
    /// The element-wise mean trajectory (no single candidate is selected).
    Mean,
}

impl std::str::FromStr for Selection {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "random" => Ok(Self::Random),
            "medoid" => Ok(Self::Medoid),
            "mean" => Ok(Self::Mean),
            o => Err(format!("unknown selection `{o}` (random, medoid, mean)")),
        }
    }
}

/// Where the controller's desired speed comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum SpeedSource {
    /// Algorithm 1's speed of the chosen trajectory (the paper: speed and path from one candidate).
    #[default]
    Selected,
    /// The median of all candidates' Algorithm 1 speeds; the path still comes from the chosen trajectory. One draw of
    /// a random candidate is a noisy estimate of the speed the set agrees on: at a stop where most candidates stand
    /// still, a few moving ones would otherwise release the brake on the frames they happen to be drawn.
    Median,
}

impl std::str::FromStr for SpeedSource {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "selected" => Ok(Self::Selected),
            "median" => Ok(Self::Median),
            o => Err(format!("unknown speed source `{o}` (selected, median)")),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlanningConfig {
    /// Safety-rule threshold λ on σ²_s ((m/s)²); `None` disables the rule.
    pub lambda: Option<f64>,
    pub selection: Selection,
    /// The desired speed: the chosen candidate's, or the median over all candidates.
    pub speed_source: SpeedSource,
    /// Aim rule for Algorithm 1's yaw. The paper's rule by default.
    pub yaw_aim_rule: AimRule,
    /// Histogram bin width (m/s) for the speed entropy.
    pub entropy_bin_width: f64,
    /// Arc length (m) at which the speed-independent lateral heading is read.
    pub lateral_arc_length: f64,
    /// Seed of the random selection.
    pub seed: u64,
    pub controller: ControllerConfig,
    /// The paper's naïve baseline (Fig. 4): subtract this much (m/s) from every desired speed, floored at 0.
    #[serde(default)]
    pub naive_speed_reduction: f64,
    /// TF++'s creep override for a car standing still too long (needs sensor stamps).
    #[serde(default)]
    pub creep: CreepConfig,
}

impl Default for PlanningConfig {
    fn default() -> Self {
        Self {
            lambda: Some(0.4),
            selection: Selection::Random,
            speed_source: SpeedSource::default(),
            yaw_aim_rule: AimRule::FarthestWithin,
            entropy_bin_width: 0.5,
            lateral_arc_length: 3.0,
            seed: 0,
            controller: ControllerConfig::default(),
            naive_speed_reduction: 0.0,
            creep: CreepConfig::default(),
        }
    }
}

/// geometry_msgs/Twist in REP-103 `base_link`: linear.x m/s, angular.z rad/s (positive = left).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct Twist {
    pub linear_x: f64,
    pub angular_z: f64,
}

/// Everything one frame's planning produced (trajectories still in the CARLA frame).
#[derive(Debug, Clone, Serialize)]
pub struct Plan {
    pub speeds: Vec<f64>,
    /// Per-candidate yaw, degrees, CARLA sign (positive right).
    pub yaws_deg: Vec<f64>,
    pub uncertainty: Uncertainty,
    /// The selected candidate; `None` for the `mean` policy.
    pub selected: Option<usize>,
    pub chosen: Trajectory,
    /// Algorithm 1 speed of the chosen trajectory (or the candidates' median, per `speed_source`), before the
    /// safety rule.
    pub planned_speed: f64,
    /// After the safety rule.
    pub desired_speed: f64,
    pub safety_brake: bool,
    pub control: VehicleControl,
    pub twist: Twist,
    pub aim_point: [f32; 2],
    /// Whether TF++'s creep or the back-off replaced the controller's output this frame.
    pub creep: Override,
}

/// Stateful planner: owns the PID windows and the selection RNG.
#[derive(Debug)]
pub struct Planner {
    pub cfg: PlanningConfig,
    controller: Controller,
    rng: rand_chacha::ChaCha8Rng,
}

impl Planner {
    pub fn new(cfg: PlanningConfig) -> Self {
        Self { controller: Controller::new(cfg.controller.clone()), rng: rand_chacha::ChaCha8Rng::seed_from_u64(cfg.seed), cfg }
    }

    pub fn select(&mut self, cands: &[Trajectory]) -> (Option<usize>, Trajectory) {
        match self.cfg.selection {
            Selection::Random => {
                let i = self.rng.gen_range(0..cands.len());
                (Some(i), cands[i])
            }
            Selection::Medoid => {
                let i = medoid(cands);
                (Some(i), cands[i])
            }
            Selection::Mean => (None, mean_trajectory(cands)),
        }
    }

    /// Plan one frame. `cands` must be non-empty; `ego_speed` in m/s.
    pub fn plan(&mut self, cands: &[Trajectory], ego_speed: f64) -> Plan {
        assert!(!cands.is_empty(), "planning needs at least one candidate");
        let speeds: Vec<f64> = cands.iter().map(candidate_speed).collect();
        let yaws_deg: Vec<f64> = cands.iter().map(|t| candidate_yaw_deg(t, self.cfg.yaw_aim_rule, &self.cfg.controller)).collect();
        let uncertainty = Uncertainty::compute(cands, &speeds, &yaws_deg, self.cfg.lateral_arc_length, self.cfg.entropy_bin_width);
        let (selected, chosen) = self.select(cands);
        let planned_speed = match self.cfg.speed_source {
            SpeedSource::Selected => candidate_speed(&chosen),
            SpeedSource::Median => median(&speeds),
        };
        let safety_brake = self.cfg.lambda.is_some_and(|l| uncertainty.speed_var > l);
        let desired_speed = if safety_brake { 0.0 } else { (planned_speed - self.cfg.naive_speed_reduction).max(0.0) };
        let out = self.controller.step(&chosen, ego_speed, desired_speed);
        let twist = twist_from_aim(out.aim_point, if out.brake { 0.0 } else { desired_speed });
        Plan {
            speeds,
            yaws_deg,
            uncertainty,
            selected,
            chosen,
            planned_speed,
            desired_speed,
            safety_brake,
            control: out.control,
            twist,
            aim_point: out.aim_point,
            creep: Override::None,
        }
    }

    /// Full brake, for missing or invalid inputs (the PID windows still advance, as on a braking tick).
    pub fn brake(&mut self, ego_speed: f64) -> VehicleControl {
        let still: Trajectory = [[0.0; 2]; 8];
        self.controller.step(&still, ego_speed, 0.0).control
    }
}

/// Pure-pursuit yaw rate towards the aim point (CARLA frame) at speed v: ω = v · 2·y / L², returned in REP-103
/// (positive = left, so the CARLA y flips sign).
pub fn twist_from_aim(aim_carla: [f32; 2], v: f64) -> Twist {
    let (x, y_left) = (aim_carla[0] as f64, -(aim_carla[1] as f64));
    let l2 = x * x + y_left * y_left;
    let angular_z = if l2 > 1e-6 { v * 2.0 * y_left / l2 } else { 0.0 };
    Twist { linear_x: v, angular_z }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn traj(v: f32, lat: f32) -> Trajectory {
        std::array::from_fn(|i| [v * 0.25 * (i + 1) as f32, lat * (i + 1) as f32])
    }

    #[test]
    fn nearest_rank_quantiles_by_hand() {
        let five = [1.0, 2.0, 3.0, 4.0, 5.0];
        // round(4 · 0.5) = 2, round(4 · 0.9) = round(3.6) = 4, round(4 · 0.1) = 0.
        assert_eq!([quantile_sorted(&five, 0.5), quantile_sorted(&five, 0.9), quantile_sorted(&five, 0.1)], [3.0, 5.0, 1.0]);
        // Even length: round(1.5) = 2, the upper middle.
        assert_eq!(quantile_sorted(&[1.0, 2.0, 3.0, 4.0], 0.5), 3.0);
    }

    #[test]
    fn algorithm1_speed_and_yaw_by_hand() {
        // wp1 = (1, 0.2), wp3 = (2, 0.4) for v=2, lat=0.1 per step... use explicit points instead:
        let mut t: Trajectory = [[0.0; 2]; 8];
        let pts = [[0.5, 0.1], [1.0, 0.3], [1.6, 0.6], [2.2, 1.0], [2.8, 1.5], [3.3, 2.1], [3.8, 2.8], [4.2, 3.5]];
        for (i, p) in pts.iter().enumerate() {
            t[i] = *p;
        }
        // speed = ‖(1.0, 0.3) − (2.2, 1.0)‖·2 = √(1.44 + 0.49)·2 = √1.93·2 = 2.778488…
        let s = candidate_speed(&t);
        assert!((s - 1.93f64.sqrt() * 2.0).abs() < 1e-6);
        // speed < 5.5 → maxdist 2.25. Distances: 0.51, 1.044, 1.709, 2.419, … → farthest within is wp2 (1.6, 0.6).
        assert_eq!(aim_index(&t, AimRule::FarthestWithin, 2.25), 2);
        let yaw = candidate_yaw_deg(&t, AimRule::FarthestWithin, &ControllerConfig::default());
        assert!((yaw - 0.6f64.atan2(1.6).to_degrees()).abs() < 1e-4, "{yaw}");
        // TF++'s rule takes the first at ≥ 2.25: wp3.
        assert_eq!(aim_index(&t, AimRule::FirstBeyond, 2.25), 3);
        // Fallbacks: nothing within → nearest; nothing beyond → last.
        let far = traj(40.0, 0.0); // wp0 at 10 m
        assert_eq!(aim_index(&far, AimRule::FarthestWithin, 3.0), 0);
        assert_eq!(aim_index(&traj(0.1, 0.0), AimRule::FirstBeyond, 3.0), 7);
    }

    #[test]
    fn sample_variances_by_hand() {
        // Speeds 2, 4, 6 → mean 4, Σ(x−m)² = 8, ddof=1 → 4.
        assert!((sample_variance(&[2.0, 4.0, 6.0]) - 4.0).abs() < 1e-12);
        assert_eq!(sample_variance(&[3.0]), 0.0);
        let cands = [traj(2.0, 0.0), traj(4.0, 0.0), traj(6.0, 0.0)];
        let mut p = Planner::new(PlanningConfig { lambda: None, ..Default::default() });
        let plan = p.plan(&cands, 3.0);
        // candidate speed of traj(v) = ‖wp1 − wp3‖·2 = (0.5 v)·2 = v
        for (s, v) in plan.speeds.iter().zip([2.0, 4.0, 6.0]) {
            assert!((s - v).abs() < 1e-5);
        }
        assert!((plan.uncertainty.speed_var - 4.0).abs() < 1e-4);
        assert!(plan.uncertainty.yaw_var.abs() < 1e-9, "straight candidates have zero yaw variance");
    }

    #[test]
    fn safety_rule_brakes_above_lambda_only() {
        let cands = [traj(2.0, 0.0), traj(4.0, 0.0), traj(6.0, 0.0)]; // σ²_s = 4
        let mut p = Planner::new(PlanningConfig { lambda: Some(3.9), selection: Selection::Medoid, ..Default::default() });
        let plan = p.plan(&cands, 3.0);
        assert!(plan.safety_brake);
        assert_eq!(plan.desired_speed, 0.0);
        assert_eq!(plan.control.brake, 1.0);
        assert_eq!(plan.twist.linear_x, 0.0);
        let mut p = Planner::new(PlanningConfig { lambda: Some(4.1), selection: Selection::Medoid, ..Default::default() });
        let plan = p.plan(&cands, 3.0);
        assert!(!plan.safety_brake);
        assert_eq!(plan.selected, Some(1), "the middle candidate is the medoid");
        assert!((plan.desired_speed - 4.0).abs() < 1e-5);
    }

    #[test]
    fn selection_policies() {
        let cands = [traj(2.0, 0.0), traj(4.0, 0.2), traj(9.0, 0.0)];
        let m = mean_trajectory(&cands);
        assert!((m[7][0] - 2.0 * 5.0).abs() < 1e-5 && (m[7][1] - 1.6 / 3.0).abs() < 1e-5);
        let mut p = Planner::new(PlanningConfig { selection: Selection::Mean, lambda: None, ..Default::default() });
        assert_eq!(p.plan(&cands, 0.0).selected, None);
        // Random is seeded: two planners with one seed agree, and over many draws every index shows up.
        let mut a = Planner::new(PlanningConfig::default());
        let mut b = Planner::new(PlanningConfig::default());
        let da: Vec<_> = (0..50).map(|_| a.select(&cands).0.unwrap()).collect();
        let db: Vec<_> = (0..50).map(|_| b.select(&cands).0.unwrap()).collect();
        assert_eq!(da, db);
        for i in 0..3 {
            assert!(da.contains(&i));
        }
    }

    #[test]
    fn median_speed_source_brakes_when_most_candidates_stand_still() {
        // Three of five candidates stand still, two move at 3 and 5 m/s: the median speed is 0 (brake) whichever
        // candidate's path is drawn; with the chosen candidate's own speed a moving draw would drive.
        let cands = [traj(0.0, 0.0), traj(3.0, 0.0), traj(0.0, 0.0), traj(5.0, 0.0), traj(0.0, 0.0)];
        assert_eq!(median(&[3.0, 0.0, 5.0, 0.0, 0.0]), 0.0);
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), 2.5);
        let cfg = |speed_source| PlanningConfig { lambda: None, speed_source, ..Default::default() };
        let (mut paper, mut med) = (Planner::new(cfg(SpeedSource::Selected)), Planner::new(cfg(SpeedSource::Median)));
        let mut moving_draws = 0;
        for _ in 0..40 {
            let (a, b) = (paper.plan(&cands, 1.0), med.plan(&cands, 1.0));
            assert_eq!(a.selected, b.selected, "same seed, same draws: only the speed differs");
            assert_eq!(b.desired_speed, 0.0);
            assert_eq!(b.control.brake, 1.0);
            if matches!(a.selected, Some(1 | 3)) {
                moving_draws += 1;
                assert!(a.desired_speed >= 3.0 - 1e-5 && a.control.brake == 0.0);
            }
        }
        assert!(moving_draws > 0);
        assert_eq!("median".parse::<SpeedSource>(), Ok(SpeedSource::Median));
        assert!("mode".parse::<SpeedSource>().is_err());
    }

    #[test]
    fn twist_turns_left_for_a_left_target() {
        // Aim 3 m ahead, 1 m LEFT = CARLA y −1. ω = v·2·y/L² = 2·2·1/10 = 0.4 rad/s, positive (left) in REP-103.
        let t = twist_from_aim([3.0, -1.0], 2.0);
        assert!((t.angular_z - 0.4).abs() < 1e-9 && t.linear_x == 2.0);
    }
}
