//! Uncertainty measures over the candidate set: the paper's σ²_s and σ²_y, plus its stated future work
//! (speed entropy, number of speed modes, and a lateral measure that does not depend on speed).
use super::trajectory::{sample_variance, Trajectory};
use serde::Serialize;

#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Uncertainty {
    /// σ²_s: sample variance (ddof = 1) of the candidate speeds, (m/s)².
    pub speed_var: f64,
    /// σ²_y: sample variance of the candidate yaws, deg².
    pub yaw_var: f64,
    pub speed_mean: f64,
    /// Shannon entropy (nats) of the candidate speeds binned at `entropy_bin_width`; 0 when all agree.
    pub speed_entropy: f64,
    /// Local maxima of a Gaussian KDE of the speeds with Scott's bandwidth σ·n^(−1/5).
    pub speed_modes: usize,
    /// Sample variance (deg²) of the bearing, seen from the ego origin, of each path's point at a fixed arc
    /// length (`lateral_arc_length`): where the path goes, whatever the speed along it.
    pub lateral_var: f64,
    /// Candidates long enough to reach that arc length (the rest are excluded from `lateral_var`).
    pub lateral_count: usize,
}

impl Uncertainty {
    pub fn compute(cands: &[Trajectory], speeds: &[f64], yaws: &[f64], lateral_arc_length: f64, entropy_bin_width: f64) -> Self {
        let bearings: Vec<f64> = cands.iter().filter_map(|t| bearing_at_arc_length(t, lateral_arc_length)).collect();
        Self {
            speed_var: sample_variance(speeds),
            yaw_var: sample_variance(yaws),
            speed_mean: speeds.iter().sum::<f64>() / speeds.len().max(1) as f64,
            speed_entropy: histogram_entropy(speeds, entropy_bin_width),
            speed_modes: kde_modes(speeds),
            lateral_var: sample_variance(&bearings),
            lateral_count: bearings.len(),
        }
    }
}

/// Entropy (nats) of the histogram of `v` with bins [k·w, (k+1)·w), summed in bin order so that the same speeds
/// give the same bits (a hash map's order changes from run to run, and with it the last bit of the sum).
pub fn histogram_entropy(v: &[f64], w: f64) -> f64 {
    let mut counts = std::collections::BTreeMap::<i64, usize>::new();
    for x in v {
        *counts.entry((x / w).floor() as i64).or_default() += 1;
    }
    let n = v.len() as f64;
    counts.values().map(|&c| c as f64 / n).map(|p| -p * p.ln()).sum()
}

/// Number of modes of a 1-D Gaussian KDE with Scott's rule (scipy `gaussian_kde` default: bandwidth =
/// sample std · n^(−1/5)), counted as strict local maxima on a 512-point grid spanning ±3 bandwidths beyond the data.
pub fn kde_modes(v: &[f64]) -> usize {
    let n = v.len();
    if n == 0 {
        return 0;
    }
    let h = sample_variance(v).sqrt() * (n as f64).powf(-0.2);
    if !(h > 1e-9) {
        return 1; // all candidates agree
    }
    let (lo, hi) = v.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| (a.min(x), b.max(x)));
    let (lo, hi) = (lo - 3.0 * h, hi + 3.0 * h);
    const G: usize = 512;
    let dens: Vec<f64> = (0..G)
        .map(|i| {
            let x = lo + (hi - lo) * i as f64 / (G - 1) as f64;
            v.iter().map(|&s| (-0.5 * ((x - s) / h).powi(2)).exp()).sum::<f64>()
        })
        .collect();
    // A plateau counts once (at its left edge).
    (1..G - 1).filter(|&i| dens[i] > dens[i - 1] && dens[i] >= dens[i + 1]).count()
}

/// Bearing (degrees, CARLA sign) from the origin to the point at arc length `s` along origin → wp0 → … → wp7.
/// `None` when the path is shorter than `s` (a stopping candidate has no direction to speak of).
pub fn bearing_at_arc_length(t: &Trajectory, s: f64) -> Option<f64> {
    let mut prev = [0.0f64, 0.0];
    let mut acc = 0.0;
    for wp in t {
        let p = [wp[0] as f64, wp[1] as f64];
        let seg = (p[0] - prev[0]).hypot(p[1] - prev[1]);
        if seg > 0.0 && acc + seg >= s {
            let f = (s - acc) / seg;
            let q = [prev[0] + f * (p[0] - prev[0]), prev[1] + f * (p[1] - prev[1])];
            return Some(q[1].atan2(q[0]).to_degrees());
        }
        acc += seg;
        prev = p;
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn entropy_is_summed_in_bin_order() {
        // 40 bins of unequal counts: any other summation order may round differently.
        let v: Vec<f64> = (0..400).map(|i| ((i * i) % 40) as f64 * 0.5 + 0.01 * (i % 7) as f64).collect();
        let mut counts = vec![0usize; 40];
        v.iter().for_each(|x| counts[(x / 0.5).floor() as usize] += 1);
        let want: f64 = counts.iter().filter(|&&c| c > 0).map(|&c| c as f64 / 400.0).map(|p| -p * p.ln()).sum();
        assert_eq!(histogram_entropy(&v, 0.5).to_bits(), want.to_bits());
    }

    #[test]
    fn entropy_by_hand() {
        // Bins of 0.5: {0.1, 0.2} → bin 0, {1.1} → bin 2, {3.0} → bin 6: p = ½, ¼, ¼.
        let h = histogram_entropy(&[0.1, 0.2, 1.1, 3.0], 0.5);
        let want = -(0.5f64 * 0.5f64.ln() + 2.0 * 0.25 * 0.25f64.ln());
        assert!((h - want).abs() < 1e-12);
        assert_eq!(histogram_entropy(&[2.0; 10], 0.5), 0.0);
    }

    #[test]
    fn kde_mode_counts() {
        assert_eq!(kde_modes(&[4.0; 16]), 1);
        let one: Vec<f64> = (0..64).map(|i| 4.0 + 0.01 * (i as f64 - 32.0)).collect();
        assert_eq!(kde_modes(&one), 1);
        // Stop-or-go: half near 0, half near 6 m/s → two modes.
        let two: Vec<f64> = (0..64).map(|i| if i % 2 == 0 { 0.1 * (i % 5) as f64 } else { 6.0 + 0.1 * (i % 3) as f64 }).collect();
        assert_eq!(kde_modes(&two), 2);
        let three: Vec<f64> = (0..90).map(|i| [0.0, 4.0, 8.0][i % 3] + 0.05 * (i % 4) as f64).collect();
        assert_eq!(kde_modes(&three), 3);
    }

    #[test]
    fn bearing_ignores_speed() {
        // Same path (a straight line at 30° right) driven at 2 m/s and at 8 m/s: same bearing at 3 m.
        let dir = [30f64.to_radians().cos() as f32, 30f64.to_radians().sin() as f32];
        let path = |v: f32| -> Trajectory { std::array::from_fn(|i| [dir[0] * v * 0.25 * (i + 1) as f32, dir[1] * v * 0.25 * (i + 1) as f32]) };
        let slow = bearing_at_arc_length(&path(2.0), 3.0).unwrap();
        let fast = bearing_at_arc_length(&path(8.0), 3.0).unwrap();
        assert!((slow - 30.0).abs() < 1e-4 && (fast - 30.0).abs() < 1e-4);
        // 1 m/s covers only 2 m: excluded.
        assert_eq!(bearing_at_arc_length(&path(1.0), 3.0), None);
        // An L-shaped path: 2 m straight, then 2 m to the right; at s = 3 the point is (2, 1) → atan2(1, 2).
        let mut l: Trajectory = [[2.0, 2.0]; 8];
        l[0] = [1.0, 0.0];
        l[1] = [2.0, 0.0];
        l[2] = [2.0, 1.0];
        let b = bearing_at_arc_length(&l, 3.0).unwrap();
        assert!((b - 1f64.atan2(2.0).to_degrees()).abs() < 1e-4);
    }
}
