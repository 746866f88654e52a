//! Trajectories as the planner sees them (CARLA ego frame), and the statistics over a candidate set.
use serde::{Deserialize, Serialize};

/// Waypoints per trajectory.
pub const HORIZON: usize = 8;
/// Seconds between waypoints.
pub const WAYPOINT_DT: f64 = 0.25;

/// HORIZON waypoints (x, y), WAYPOINT_DT apart, metres, CARLA ego frame; wp[0] is at t + WAYPOINT_DT.
pub type Trajectory = [[f32; 2]; HORIZON];

/// Which waypoint a yaw / steering angle aims at.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AimRule {
    /// EnDfuser Algorithm 1: the farthest waypoint whose distance from the origin is ≤ maxdist
    /// (the nearest waypoint if none is that close).
    FarthestWithin,
    /// TF++ `control_pid`: the first waypoint in time order whose distance is ≥ the aim distance
    /// (the last waypoint if none is that far).
    FirstBeyond,
}

pub fn aim_index(t: &Trajectory, rule: AimRule, dist: f64) -> usize {
    let d = |i: usize| (t[i][0] as f64).hypot(t[i][1] as f64);
    match rule {
        AimRule::FarthestWithin => {
            let within = (0..t.len()).filter(|&i| d(i) <= dist).max_by(|&a, &b| d(a).total_cmp(&d(b)));
            within.unwrap_or_else(|| (0..t.len()).min_by(|&a, &b| d(a).total_cmp(&d(b))).unwrap())
        }
        AimRule::FirstBeyond => (0..t.len()).find(|&i| d(i) >= dist).unwrap_or(t.len() - 1),
    }
}

/// Algorithm 1, line 4: κ_spd = ‖wp₁ − wp₃‖ · 2 (m/s): the distance covered between t = 0.5 s and t = 1.0 s, × 2.
/// (The paper typesets ‖·‖²; TF++'s controller, which the paper says it adopts, uses the plain L2 norm.)
pub fn candidate_speed(t: &Trajectory) -> f64 {
    ((t[1][0] - t[3][0]) as f64).hypot((t[1][1] - t[3][1]) as f64) * 2.0
}

/// Unbiased sample variance (ddof = 1); 0 for fewer than two values.
pub fn sample_variance(v: &[f64]) -> f64 {
    if v.len() < 2 {
        return 0.0;
    }
    let m = v.iter().sum::<f64>() / v.len() as f64;
    v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() - 1) as f64
}

/// The nearest-rank quantile of a non-empty ascending slice: the element at round((n − 1)·q).
pub fn quantile_sorted(sorted: &[f64], q: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

/// The median of a non-empty slice (the mean of the middle two for an even length).
pub fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let n = s.len();
    if n % 2 == 1 { s[n / 2] } else { 0.5 * (s[n / 2 - 1] + s[n / 2]) }
}

/// Flat waypoint values, 16 per trajectory (a (…, 8, 2) tensor's data in order), as trajectories.
pub fn trajectories(flat: &[f32]) -> impl Iterator<Item = Trajectory> + '_ {
    flat.chunks_exact(16).map(|c| std::array::from_fn(|w| [c[2 * w], c[2 * w + 1]]))
}

pub fn mean_trajectory(cands: &[Trajectory]) -> Trajectory {
    let n = cands.len() as f32;
    std::array::from_fn(|w| std::array::from_fn(|a| cands.iter().map(|t| t[w][a]).sum::<f32>() / n))
}

/// argmin_i Σ_j ‖τ_i − τ_j‖ over the flattened 16-vectors.
pub fn medoid(cands: &[Trajectory]) -> usize {
    let dist = |a: &Trajectory, b: &Trajectory| -> f64 {
        a.iter().zip(b).map(|(p, q)| ((p[0] - q[0]) as f64).powi(2) + ((p[1] - q[1]) as f64).powi(2)).sum::<f64>().sqrt()
    };
    (0..cands.len())
        .map(|i| (i, cands.iter().map(|c| dist(&cands[i], c)).sum::<f64>()))
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(i, _)| i)
        .unwrap()
}
