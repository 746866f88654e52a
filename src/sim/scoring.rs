//! Scoring, the way CARLA leaderboard 1.0 scores a route, in one place: the infractions and their penalty
//! factors, the route criteria that are not collisions or traffic rules, a route's summary, and the aggregation
//! over routes (and over repetitions).
//!
//! The two route criteria follow scenario_runner's `OutsideRouteLanesTest` and `InRouteTest`, for our
//! one-lane-per-direction roads:
//! - **outside route lanes**: the share of the route distance covered while the ego is in the opposite lane or
//!   more than 1.3 m (`ALLOWED_OUT_DISTANCE`) past the parking strip; not judged inside junctions. The infraction
//!   score is multiplied by (1 − share).
//! - **route deviation**: the ego is 30 m or more from its route, or has covered more than 30 % of the route
//!   15 m or more away from it; the route ends there (route completion as reached, no penalty factor).
//!
//! Distances are counted the leaderboard way: by how far the route progress advanced, not by the distance driven.
use super::dynamics::Situation;
use super::town::seg_dist;
use serde::Serialize;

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


#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub enum Infraction {
    CollisionVehicle,
    CollisionPedestrian,
    CollisionStatic,
    RedLight,
    StopSign,
}

impl Infraction {
    /// CARLA leaderboard 1.0 penalty factor.
    pub fn penalty(self) -> f64 {
        match self {
            Infraction::CollisionPedestrian => 0.5,
            Infraction::CollisionVehicle => 0.6,
            Infraction::CollisionStatic => 0.65,
            Infraction::RedLight => 0.7,
            Infraction::StopSign => 0.8,
        }
    }
}


/// Leaderboard 1.0 `route_scenario.py`'s route timeout: `int(SECONDS_GIVEN_PER_METERS · length +
/// INITIAL_SECONDS_DELAY)` with 0.8 s/m and 5 s.
pub fn route_timeout_s(route_length_m: f64) -> f64 {
    (0.8 * route_length_m + 5.0).trunc()
}

/// Leaderboard 1.0's `ActorSpeedAboveThresholdTest(speed_threshold=0.1, below_threshold_max_time=180)`: an agent
/// slower than `BLOCKED_SPEED` for longer than `BLOCKED_S` is blocked, and the route ends.
pub const BLOCKED_S: f64 = 180.0;
pub const BLOCKED_SPEED: f64 = 0.1;

/// scenario_runner `RouteCompletionTest`: the route metres up to the last route point passed, over the route's
/// length (`cum` is the route's cumulative arc length); 100 once the route is completed.
pub fn route_completion(cum: &[f64], progress: usize, done: bool) -> f64 {
    let total = cum.last().copied().unwrap_or(0.0);
    if done || total <= 0.0 {
        return 100.0;
    }
    100.0 * cum[progress.min(cum.len() - 1)] / total
}

/// What the ego touched: a traffic vehicle (by id), a walker or a town box (by index).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Contact {
    Vehicle(usize),
    Walker(usize),
    /// The map layout: buildings, poles, parked cars, light posts.
    Static(usize),
}

/// scenario_runner `CollisionTest`'s bookkeeping. The collision sensor reports every tick of contact; one counts
/// unless it is with the same actor as the last counted collision (remembered for `MAX_ID_TIME` = 5 s), or the ego
/// is within `MIN_AREA_OF_COLLISION` = 3 m of where an earlier one was counted (those places are forgotten once the
/// ego is `MAX_AREA_OF_COLLISION` = 5 m away). The map layout has actor id 0, which never becomes the last actor
/// ("Number 0: static objects -> ignore it"), so only the 3 m rule holds for it: scraping along a wall counts again
/// every few metres, a car pinned against it counts once.
#[derive(Debug, Clone, Default)]
pub struct CollisionTest {
    places: Vec<[f64; 2]>,
    last: Option<(Contact, f64)>,
}

impl CollisionTest {
    const MIN_AREA: f64 = 3.0;
    const MAX_AREA: f64 = 5.0;
    const MAX_ID_TIME: f64 = 5.0;

    /// Once per tick, before the contacts: forget far places and an old last actor.
    pub fn update(&mut self, ego: [f64; 2], time: f64) {
        self.places.retain(|p| (p[0] - ego[0]).hypot(p[1] - ego[1]) <= Self::MAX_AREA);
        if self.last.is_some_and(|(_, t)| time - t > Self::MAX_ID_TIME) {
            self.last = None;
        }
    }

    /// Does this contact count as a new collision? Registers it when it does.
    pub fn counts(&mut self, other: Contact, ego: [f64; 2], time: f64) -> bool {
        if self.last.is_some_and(|(o, _)| o == other) || self.places.iter().any(|p| (p[0] - ego[0]).hypot(p[1] - ego[1]) <= Self::MIN_AREA) {
            return false;
        }
        self.places.push(ego);
        if !matches!(other, Contact::Static(_)) {
            self.last = Some((other, time));
        }
        true
    }
}

/// Length of a stop sign's trigger area (m): the last metres of the approach lane before the stop line, where
/// CARLA puts the sign's trigger volume (and where the BEV labels paint it).
pub const STOP_AREA_M: f64 = 3.0;

/// scenario_runner `RunningStopTest`: a stop sign affects the ego while its trigger area lies within the ego's
/// position and the next `STOP_LOOKAHEAD_M` of its lane (`is_actor_affected_by_stop` with 20 one-metre steps). The
/// sign is obeyed if the ego is below `STOP_SPEED` at any tick while affected; leaving the area without that is
/// an infraction.
#[derive(Debug, Clone, Default)]
pub struct StopSignTest {
    signs: Vec<StopSign>,
}

/// One stop sign of the route, as the test has seen it.
#[derive(Debug, Clone, Copy)]
struct StopSign {
    entry: usize,
    affected: bool,
    stopped: bool,
    judged: bool,
}

impl StopSignTest {
    pub const STOP_LOOKAHEAD_M: f64 = 20.0;
    pub const STOP_SPEED: f64 = 0.1;

    /// One tick: `stops` are (entry, arc length of its stop line) along the ego's route, `s_ego` the ego's arc
    /// length and `speed` its speed. Returns the entries whose sign was run this tick (no allocation when none).
    pub fn update(&mut self, stops: impl IntoIterator<Item = (usize, f64)>, s_ego: f64, speed: f64) -> Vec<usize> {
        let mut run = vec![];
        for (entry, s_line) in stops {
            let k = match self.signs.iter().position(|s| s.entry == entry) {
                Some(k) => k,
                None => {
                    self.signs.push(StopSign { entry, affected: false, stopped: false, judged: false });
                    self.signs.len() - 1
                }
            };
            let sign = &mut self.signs[k];
            if sign.judged {
                continue;
            }
            if s_ego <= s_line && s_ego + Self::STOP_LOOKAHEAD_M >= s_line - STOP_AREA_M {
                sign.affected = true;
                sign.stopped |= speed < Self::STOP_SPEED;
            } else if sign.affected {
                sign.judged = true;
                if !sign.stopped {
                    run.push(entry);
                }
            }
        }
        run
    }
}

/// Leaderboard 1.0's infraction score: the product of the penalties, times the share of the covered route inside
/// its lanes.
pub fn infraction_score(infractions: &[(f64, Infraction)], outside_lanes_percent: f64) -> f64 {
    infractions.iter().map(|(_, k)| k.penalty()).product::<f64>() * (1.0 - outside_lanes_percent / 100.0)
}

/// Time stood still, split by the nearest reason the privileged expert has to wait (an obstacle within
/// [`StandingTime::NEAR_M`] of the bumper, or a pedestrian near the route). `free` is standing with none of them: a
/// stop the expert would not make, the time a closed-loop agent loses to a false stop or a missed restart.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct StandingTime {
    pub red_light: f64,
    pub vehicle: f64,
    pub stop_sign: f64,
    pub yield_gap: f64,
    pub hazard: f64,
    pub pedestrian: f64,
    pub free: f64,
}

impl StandingTime {
    pub const NEAR_M: f64 = 10.0;
    /// A leader slower than this (m/s) is one to wait behind.
    pub const LEADER_STILL: f64 = 1.0;
    /// A leader closer than this (m) is one to wait behind at any speed (the IDM's 4 m standstill gap + a car).
    pub const LEADER_CLOSE_M: f64 = 8.0;

    pub fn add(&mut self, sit: &Situation, dt: f64) {
        // A leader that is driving away is a reason to stand only while it is still close; beyond, the expert
        // accelerates behind it.
        let leader = sit.leader.filter(|l| l.1 < Self::LEADER_STILL || l.0 < Self::LEADER_CLOSE_M).map(|l| l.0);
        type Slot = fn(&mut StandingTime) -> &mut f64;
        let reasons: [(Option<f64>, Slot); 5] = [
            (sit.red_light_in, |s| &mut s.red_light),
            (leader, |s| &mut s.vehicle),
            (sit.stop_in, |s| &mut s.stop_sign),
            (sit.yield_in, |s| &mut s.yield_gap),
            (sit.hazard_in, |s| &mut s.hazard),
        ];
        let nearest = reasons.into_iter().filter_map(|(d, slot)| d.filter(|&d| d < Self::NEAR_M).map(|d| (d, slot))).min_by(|a, b| a.0.total_cmp(&b.0));
        let slot = match nearest {
            Some((_, slot)) => slot(self),
            None if sit.pedestrian_close => &mut self.pedestrian,
            None => &mut self.free,
        };
        *slot += dt;
    }

    pub fn total(&self) -> f64 {
        self.red_light + self.vehicle + self.stop_sign + self.yield_gap + self.hazard + self.pedestrian + self.free
    }

    pub fn sum(rows: &[RouteSummary]) -> StandingTime {
        rows.iter().fold(StandingTime::default(), |a, r| {
            let b = &r.standing_s;
            StandingTime {
                red_light: a.red_light + b.red_light,
                vehicle: a.vehicle + b.vehicle,
                stop_sign: a.stop_sign + b.stop_sign,
                yield_gap: a.yield_gap + b.yield_gap,
                hazard: a.hazard + b.hazard,
                pedestrian: a.pedestrian + b.pedestrian,
                free: a.free + b.free,
            }
        })
    }
}


#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct RouteSummary {
    pub name: String,
    pub town_seed: u64,
    pub route_seed: u64,
    pub frames: usize,
    pub route_completion: f64,
    pub infraction_score: f64,
    pub driving_score: f64,
    pub infractions: Vec<String>,
    pub seconds: f64,
    /// Distance the ego drove, km.
    pub km: f64,
    pub route_km: f64,
    pub timeout: bool,
    pub blocked: bool,
    /// The route ended in a route deviation (30 m from the route, or 30 % of it 15 m away).
    pub route_deviation: bool,
    /// Share of the covered route driven outside the route lanes (%); IS is multiplied by (1 − it / 100).
    pub outside_lanes_percent: f64,
    pub collisions_pedestrian: usize,
    pub collisions_vehicle: usize,
    pub collisions_static: usize,
    /// The static collisions by what was hit.
    pub static_hits: std::collections::BTreeMap<String, usize>,
    pub red_lights: usize,
    pub stop_signs: usize,
    /// Seconds stood still, by the reason the expert would have to wait (`free`: none).
    pub standing_s: StandingTime,
    pub scenarios: Vec<String>,
}


/// Aggregate route summaries the CARLA leaderboard way: DS, RC and IS are means over routes; infractions per km.
pub fn aggregate(rows: &[RouteSummary]) -> serde_json::Value {
    let n = rows.len().max(1) as f64;
    let mean = |f: fn(&RouteSummary) -> f64| rows.iter().map(f).sum::<f64>() / n;
    let km: f64 = rows.iter().map(|r| r.km).sum::<f64>().max(1e-9);
    let per_km = |f: fn(&RouteSummary) -> usize| rows.iter().map(f).sum::<usize>() as f64 / km;
    serde_json::json!({
        "driving_score": mean(|r| r.driving_score),
        "route_completion": mean(|r| r.route_completion),
        "infraction_score": mean(|r| r.infraction_score),
        "km_driven": km,
        "outside_lanes_percent": mean(|r| r.outside_lanes_percent),
        "static_hits": rows.iter().flat_map(|r| r.static_hits.iter()).fold(serde_json::Map::new(), |mut m, (k, n)| {
            let total = m.get(k).and_then(|v| v.as_u64()).unwrap_or(0) + *n as u64;
            m.insert(k.clone(), total.into());
            m
        }),
        "per_km": {
            "collisions_pedestrian": per_km(|r| r.collisions_pedestrian),
            "collisions_vehicle": per_km(|r| r.collisions_vehicle),
            "collisions_static": per_km(|r| r.collisions_static),
            "red_light": per_km(|r| r.red_lights),
            "stop_sign": per_km(|r| r.stop_signs),
            "timeouts": per_km(|r| usize::from(r.timeout)),
            "route_deviations": per_km(|r| usize::from(r.route_deviation)),
            "blocked": per_km(|r| usize::from(r.blocked)),
        },
        // Where the route time went while standing: `free` is time lost to stops the expert would not make.
        "standing_s": StandingTime::sum(rows),
        "per_route": rows,
    })
}


/// Mean and (sample) standard deviation across repetitions for every number in the aggregate (per-route detail
/// is kept per repetition).
pub fn mean_std(reps: &[serde_json::Value]) -> serde_json::Value {
    use serde_json::json;
    fn go(vals: &[&serde_json::Value]) -> serde_json::Value {
        match vals[0] {
            serde_json::Value::Number(_) => {
                let x: Vec<f64> = vals.iter().filter_map(|v| v.as_f64()).collect();
                let m = x.iter().sum::<f64>() / x.len() as f64;
                let sd = if x.len() > 1 { (x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (x.len() - 1) as f64).sqrt() } else { 0.0 };
                json!({"mean": m, "std": sd})
            }
            serde_json::Value::Object(o) => serde_json::Value::Object(o.keys().filter(|k| *k != "per_route").map(|k| (k.clone(), go(&vals.iter().map(|v| &v[k]).collect::<Vec<_>>()))).collect()),
            other => other.clone(),
        }
    }
    let mut out = go(&reps.iter().collect::<Vec<_>>());
    // CARLA-style top-level numbers stay plain numbers (the mean), with the spread alongside.
    for k in ["driving_score", "route_completion", "infraction_score"] {
        let (m, s) = (out[k]["mean"].clone(), out[k]["std"].clone());
        out[k] = m;
        out[format!("{k}_std")] = s;
    }
    out["per_repetition"] = json!(reps);
    out
}

/// The per-route Markdown table of an evaluation.
pub fn route_table(rows: &[RouteSummary]) -> String {
    let mut md = String::from("| route | RC | IS | DS | km | ped | veh | static | red | stop | outside lanes % | deviation | timeout | blocked | stood s (free) | scenarios |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n");
    for r in rows {
        md += &format!("| {} | {:.1} | {:.3} | {:.1} | {:.2} | {} | {} | {} | {} | {} | {:.1} | {} | {} | {} | {:.0} ({:.0}) | {} |\n", r.name, r.route_completion, r.infraction_score, r.driving_score, r.km, r.collisions_pedestrian, r.collisions_vehicle, r.collisions_static, r.red_lights, r.stop_signs, r.outside_lanes_percent, r.route_deviation, r.timeout, r.blocked, r.standing_s.total(), r.standing_s.free, r.scenarios.join(", "));
    }
    md
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn collisions_count_as_the_leaderboard_counts_them() {
        let count = |m: &mut CollisionTest, other, x: f64, t: f64| {
            m.update([x, 0.0], t);
            m.counts(other, [x, 0.0], t)
        };
        // Pinned against one wall for 10 s at 20 Hz: one collision.
        let mut m = CollisionTest::default();
        assert_eq!((0..200).filter(|&k| count(&mut m, Contact::Static(7), 0.0, k as f64 / 20.0)).count(), 1);
        // Scraping along the map layout at 1 m per tick: the layout is never the last actor, so only the 3 m rule
        // holds and every 4th metre counts (3 m from the last counted place is still "close").
        let mut m = CollisionTest::default();
        let ticks: Vec<usize> = (0..20).filter(|&k| count(&mut m, Contact::Static(7), 100.0 + k as f64, k as f64 / 20.0)).collect();
        assert_eq!(ticks, vec![0, 4, 8, 12, 16]);
        // Along one vehicle (an actor): counted at k = 0, then again only once it is forgotten as the last actor
        // (t − 0 > 5 s, k = 101); the first place is far behind by then.
        let mut m = CollisionTest::default();
        let ticks: Vec<usize> = (0..150).filter(|&k| count(&mut m, Contact::Vehicle(7), 100.0 + k as f64, k as f64 / 20.0)).collect();
        assert_eq!(ticks, vec![0, 101]);
        // Two actors: A at x = 0 counts; B at x = 2 is within 3 m of it; B at 3.5 counts; A at 4 is within 3 m of 3.5.
        let mut m = CollisionTest::default();
        let got: Vec<bool> = [(Contact::Vehicle(1), 0.0), (Contact::Vehicle(2), 2.0), (Contact::Vehicle(2), 3.5), (Contact::Vehicle(1), 4.0)]
            .into_iter()
            .enumerate()
            .map(|(k, (o, x))| count(&mut m, o, x, k as f64 * 0.05))
            .collect();
        assert_eq!(got, vec![true, false, true, false]);
    }

    #[test]
    fn route_timeout_and_blocking_are_the_leaderboards() {
        // int(0.8 s/m · L + 5 s): 340 m → 277 s (ours was L/2 + 30 = 200 s); 1234.5 m → 992 s.
        assert_eq!(route_timeout_s(340.0), 277.0);
        assert_eq!(route_timeout_s(1234.5), 992.0);
        assert_eq!(route_timeout_s(0.0), 5.0);
        assert_eq!((BLOCKED_S, BLOCKED_SPEED), (180.0, 0.1));
    }

    #[test]
    fn route_completion_is_route_metres_to_the_last_point_passed() {
        // Points 0, 1, 3, 6, 10 m along: at point 2, 3 of 10 m (not (2 + 2) / 5 points).
        let cum = [0.0, 1.0, 3.0, 6.0, 10.0];
        assert_eq!(route_completion(&cum, 2, false), 30.0);
        assert_eq!(route_completion(&cum, 0, false), 0.0);
        assert_eq!(route_completion(&cum, 3, true), 100.0);
    }

    #[test]
    fn a_stop_sign_is_obeyed_by_a_stop_anywhere_its_area_is_within_the_lookahead() {
        // Stop line at 100 m, trigger area 97–100 m: affected from 77 m (20 m look-ahead reaches 97) to 100 m.
        let drive = |speed_at: &dyn Fn(f64) -> f64| {
            let mut t = StopSignTest::default();
            let mut run = vec![];
            for k in 0..1500 {
                let s = 50.0 + k as f64 * 0.1;
                run.extend(t.update([(3, 100.0)], s, speed_at(s)));
            }
            run
        };
        assert_eq!(drive(&|_| 5.0), vec![3], "never stopping runs it, judged once");
        assert!(drive(&|s| if (78.0..78.2).contains(&s) { 0.05 } else { 5.0 }).is_empty(), "a stop 22 m before the line, inside the look-ahead, obeys it (our old 8 m rule did not)");
        assert_eq!(drive(&|s| if (70.0..70.2).contains(&s) { 0.0 } else { 5.0 }), vec![3], "a stop before the area is within 20 m does not count");
        assert_eq!(drive(&|s| if (100.5..100.7).contains(&s) { 0.0 } else { 5.0 }), vec![3], "a stop past the line is too late");
        assert_eq!(drive(&|_| 0.2), vec![3], "0.2 m/s is not a stop (below 0.1 is)");
    }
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
