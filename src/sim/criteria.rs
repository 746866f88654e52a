//! The two route criteria of CARLA leaderboard 1.0 that are not collisions or traffic rules, as scenario_runner's
//! `OutsideRouteLanesTest` and `InRouteTest` define them, for our one-lane-per-direction roads:
//! - **outside route lanes**: the share of the route distance covered while the ego is in the opposite lane or
//!   more than 1.3 m (`ALLOWED_OUT_DISTANCE`) past the parking strip; not judged inside junctions. The infraction
//!   score is multiplied by (1 − share).
//! - **route deviation**: the ego is 30 m or more from its route, or has covered more than 30 % of the route
//!   15 m or more away from it; the route ends there (route completion as reached, no penalty factor).
//!
//! Distances are counted the leaderboard way: by how far the route progress advanced, not by the distance driven.
use super::town::seg_dist;

/// scenario_runner `OutsideRouteLanesTest.ALLOWED_OUT_DISTANCE` (m).
pub const ALLOWED_OUT_M: f64 = 1.3;
/// `InRouteTest` `offroad_max` / `offroad_min` (m) and `MAX_ROUTE_PERCENTAGE`.
pub const OFFROAD_MAX_M: f64 = 30.0;
pub const OFFROAD_MIN_M: f64 = 15.0;
pub const MAX_OUT_OF_ROUTE_SHARE: f64 = 0.30;

/// The cross-section of the route's side of the road (m).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LaneGeometry {
    pub lane_width: f64,
    pub parking_width: f64,
}

impl LaneGeometry {
    /// Is a signed offset from the route lane's centre line (REP-103: left positive) outside the route lanes?
    /// Left of the centre line is the opposite lane; on the right the parking strip still counts as lane.
    pub fn outside(&self, offset_left: f64) -> bool {
        offset_left > self.lane_width / 2.0 || offset_left < -(self.lane_width / 2.0 + self.parking_width + ALLOWED_OUT_M)
    }
}

#[derive(Debug, Clone, Default, PartialEq)]
pub struct RouteCriteria {
    /// Route distance covered so far (m).
    pub covered_m: f64,
    /// Of that, covered outside the route lanes.
    pub outside_m: f64,
    /// Of that, covered 15 m or more from the route.
    pub far_m: f64,
    /// Time of the route deviation, if any.
    pub deviated_at: Option<f64>,
}

/// Signed distance (left positive) of `p` from the route near index `i`, and its absolute distance: the nearer of
/// the segments before and after the route point.
pub fn route_offset(route: &[[f64; 2]], i: usize, p: [f64; 2]) -> (f64, f64) {
    let n = route.len();
    let i = i.min(n - 1);
    let signed = |a: [f64; 2], b: [f64; 2]| {
        let d = seg_dist(p, a, b).0;
        let left = (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0]) >= 0.0;
        (if left { d } else { -d }, d)
    };
    [(i.saturating_sub(1), i), (i, (i + 1).min(n - 1))]
        .into_iter()
        .filter(|(a, b)| a != b)
        .map(|(a, b)| signed(route[a], route[b]))
        .min_by(|x, y| x.1.total_cmp(&y.1))
        .unwrap_or_else(|| {
            // A one-point route: the distance to that point.
            let d = (p[0] - route[i][0]).hypot(p[1] - route[i][1]);
            (d, d)
        })
}

impl RouteCriteria {
    /// One tick: the route progress moved from index `from` to `to` (of `route`, cumulative lengths `cum`); the
    /// ego is at `p` at time `t`, inside a junction or not.
    pub fn update(&mut self, route: &[[f64; 2]], cum: &[f64], from: usize, to: usize, p: [f64; 2], in_junction: bool, lanes: LaneGeometry, t: f64) {
        let (offset, dist) = route_offset(route, to, p);
        let step = cum[to] - cum[from.min(to)];
        self.covered_m += step;
        if !in_junction && lanes.outside(offset) {
            self.outside_m += step;
        }
        if dist >= OFFROAD_MIN_M {
            self.far_m += step;
        }
        let total = cum.last().copied().unwrap_or(0.0).max(1e-9);
        if self.deviated_at.is_none() && (dist >= OFFROAD_MAX_M || self.far_m / total > MAX_OUT_OF_ROUTE_SHARE) {
            self.deviated_at = Some(t);
        }
    }

    /// Percentage of the covered route driven outside the route lanes (the leaderboard's `percentage`).
    pub fn outside_percent(&self) -> f64 {
        if self.covered_m > 0.0 {
            100.0 * self.outside_m / self.covered_m
        } else {
            0.0
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::town::arc_lengths;

    const LANES: LaneGeometry = LaneGeometry { lane_width: 3.5, parking_width: 2.5 };

    /// A straight route along +x, points 1 m apart.
    fn straight(n: usize) -> (Vec<[f64; 2]>, Vec<f64>) {
        let r: Vec<[f64; 2]> = (0..n).map(|i| [i as f64, 0.0]).collect();
        let c = arc_lengths(&r);
        (r, c)
    }

    #[test]
    fn lane_boundaries_follow_the_cross_section() {
        // Opposite lane begins at the centre line, 1.75 m left; the sidewalk at 1.75 + 2.5 = 4.25 m right, and
        // outside begins 1.3 m onto it, at 5.55 m.
        assert!(!LANES.outside(1.7) && LANES.outside(1.8));
        assert!(!LANES.outside(-3.0) && !LANES.outside(-5.5) && LANES.outside(-5.6));
    }

    #[test]
    fn offsets_are_signed_left_positive() {
        let (r, _) = straight(10);
        let (o, d) = route_offset(&r, 4, [4.5, 2.0]);
        assert!((o - 2.0).abs() < 1e-12 && (d - 2.0).abs() < 1e-12);
        let (o, _) = route_offset(&r, 4, [3.5, -1.0]);
        assert!((o + 1.0).abs() < 1e-12);
    }

    #[test]
    fn outside_share_counts_route_distance_covered_in_the_opposite_lane() {
        let (r, c) = straight(101);
        let mut k = RouteCriteria::default();
        // 100 m of route, 1 m per tick; metres 20–49 driven 2 m left (the opposite lane), 60–69 on the parking
        // strip (3 m right, fine), 80–84 inside a junction 2 m left (not judged).
        for i in 0..100 {
            let y = match i {
                20..=49 => 2.0,
                60..=69 => -3.0,
                80..=84 => 2.0,
                _ => 0.0,
            };
            k.update(&r, &c, i, i + 1, [(i + 1) as f64, y], (80..=84).contains(&i), LANES, i as f64);
        }
        assert!((k.covered_m - 100.0).abs() < 1e-9);
        assert!((k.outside_m - 30.0).abs() < 1e-9, "{k:?}");
        assert!((k.outside_percent() - 30.0).abs() < 1e-9);
        assert_eq!(k.deviated_at, None);
    }

    #[test]
    fn route_deviation_at_30_m_or_30_percent_beyond_15_m() {
        let (r, c) = straight(101);
        // 30 m away at once: deviated.
        let mut k = RouteCriteria::default();
        k.update(&r, &c, 0, 1, [1.0, 29.0], false, LANES, 0.0);
        assert_eq!(k.deviated_at, None);
        k.update(&r, &c, 1, 2, [2.0, 30.0], false, LANES, 0.05);
        assert_eq!(k.deviated_at, Some(0.05));
        // 20 m away for 30 m of the 100 m route: not yet; the 31st metre tips it over 30 %.
        let mut k = RouteCriteria::default();
        for i in 0..30 {
            k.update(&r, &c, i, i + 1, [(i + 1) as f64, -20.0], false, LANES, i as f64);
        }
        assert_eq!(k.deviated_at, None);
        k.update(&r, &c, 30, 31, [31.0, -20.0], false, LANES, 30.0);
        assert_eq!(k.deviated_at, Some(30.0));
    }
}
