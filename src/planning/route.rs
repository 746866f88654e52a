//! The route as a leaderboard agent gets it: target points, each with the road option CARLA's global plan gives it,
//! TF++'s route planner over them, and TF++'s driving command (the road option of the previous target point).

use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

/// CARLA's `RoadOption`, with its integer codes (the TF++ dataset's `command` and `next_command`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RoadOption {
    Void = -1,
    Left = 1,
    Right = 2,
    Straight = 3,
    #[default]
    LaneFollow = 4,
    ChangeLaneLeft = 5,
    ChangeLaneRight = 6,
}

impl RoadOption {
    pub const ALL: [RoadOption; 7] =
        [Self::Void, Self::Left, Self::Right, Self::Straight, Self::LaneFollow, Self::ChangeLaneLeft, Self::ChangeLaneRight];

    pub fn code(self) -> i64 {
        self as i64
    }

    /// The option with this code; `None` for a code CARLA does not define.
    pub fn from_code(code: i64) -> Option<Self> {
        Self::ALL.into_iter().find(|o| o.code() == code)
    }

    /// The snake_case name, as serde writes it and [`str::parse`] reads it.
    pub fn name(self) -> &'static str {
        match self {
            Self::Void => "void",
            Self::Left => "left",
            Self::Right => "right",
            Self::Straight => "straight",
            Self::LaneFollow => "lane_follow",
            Self::ChangeLaneLeft => "change_lane_left",
            Self::ChangeLaneRight => "change_lane_right",
        }
    }

    /// TF++'s `command_to_one_hot` of a code: 1..=6 set index code − 1; VOID and every other code count as
    /// LANEFOLLOW (index 3).
    pub fn one_hot(code: i64) -> [f32; 6] {
        let mut v = [0.0; 6];
        v[if (1..=6).contains(&code) { code as usize - 1 } else { 3 }] = 1.0;
        v
    }

    /// The turn CARLA's `GlobalRoutePlanner` gives a junction crossing from the lane heading on entering to the one
    /// on leaving (radians, counter-clockwise positive as in REP-103 and the simulator's world frame): STRAIGHT below
    /// 35° of heading change, otherwise LEFT or RIGHT by its sign.
    pub fn of_turn(heading_in: f64, heading_out: f64) -> Self {
        let d = (heading_out - heading_in + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
        if d.abs() < 35f64.to_radians() {
            Self::Straight
        } else if d > 0.0 {
            Self::Left
        } else {
            Self::Right
        }
    }
}

impl std::str::FromStr for RoadOption {
    type Err = String;

    /// A name ([`RoadOption::name`], case-insensitive) or a CARLA code.
    fn from_str(s: &str) -> Result<Self, String> {
        let by_name = Self::ALL.into_iter().find(|o| o.name().eq_ignore_ascii_case(s.trim()));
        by_name.or_else(|| s.trim().parse().ok().and_then(Self::from_code)).ok_or_else(|| {
            format!("`{s}` is no CARLA road option (names {:?}, or codes -1, 1..6)", Self::ALL.map(Self::name))
        })
    }
}

/// TF++ `RoutePlanner.run_step`: pop the waypoints already passed (the farthest one within `min_d`, looking no
/// further than `max_d` along the route), then target the next one. `xy` gives a waypoint's position.
pub fn route_target<T: Copy>(route: &mut VecDeque<T>, xy: impl Fn(&T) -> [f64; 2], ego: [f64; 2], min_d: f64, max_d: f64) -> Option<T> {
    match route.len() {
        0 => return None,
        1 => return Some(route[0]),
        _ => {}
    }
    let d = |p: [f64; 2]| (p[0] - ego[0]).hypot(p[1] - ego[1]);
    let (mut to_pop, mut farthest, mut cum) = (0, f64::NEG_INFINITY, 0.0);
    for i in 1..route.len() {
        if cum > max_d {
            break;
        }
        let (a, b) = (xy(&route[i - 1]), xy(&route[i]));
        cum += (b[0] - a[0]).hypot(b[1] - a[1]);
        let di = d(b);
        if di <= min_d && di > farthest {
            farthest = di;
            to_pop = i;
        }
    }
    for _ in 0..to_pop {
        if route.len() > 2 {
            route.pop_front();
        }
    }
    Some(route[1])
}

/// TF++'s driving command. Each time the target point changes, the road options of the new target and of the one
/// after it enter two deques of length 2 that start as [LANEFOLLOW, LANEFOLLOW]; `command` and `next_command` are
/// the older entries. So on approaching a junction the command is still the previous point's LANEFOLLOW, and it
/// becomes the turn once the junction's entry is passed and the target is its exit.
#[derive(Debug, Clone, Default)]
pub struct Commands {
    last_target: Option<[f64; 2]>,
    command: [RoadOption; 2],
    next: [RoadOption; 2],
}

impl Commands {
    /// This tick's target point and its option, and the option of the target after it.
    pub fn update(&mut self, target: [f64; 2], option: RoadOption, next_option: RoadOption) {
        if self.last_target != Some(target) {
            self.last_target = Some(target);
            self.command = [self.command[1], option];
            self.next = [self.next[1], next_option];
        }
    }

    pub fn command(&self) -> RoadOption {
        self.command[0]
    }

    pub fn next_command(&self) -> RoadOption {
        self.next[0]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn route_planner_pops_passed_points() {
        let mut r: VecDeque<[f64; 2]> = [[0.0, 0.0], [5.0, 0.0], [10.0, 0.0], [40.0, 0.0], [70.0, 0.0]].into();
        let xy = |p: &[f64; 2]| *p;
        // At x=0: 5 m is within 7.5 → pop up to it; target is the one after: 10 m.
        assert_eq!(route_target(&mut r, xy, [0.0, 0.0], 7.5, 50.0), Some([10.0, 0.0]));
        assert_eq!(r.len(), 4);
        // At x=9: 10 m point is 1 m away → popped; target 40.
        assert_eq!(route_target(&mut r, xy, [9.0, 0.0], 7.5, 50.0), Some([40.0, 0.0]));
        // Never pops below two points.
        assert_eq!(route_target(&mut r, xy, [69.0, 0.0], 7.5, 50.0), Some([70.0, 0.0]));
        assert_eq!(r.len(), 2);
    }

    #[test]
    fn one_hot_follows_command_to_one_hot() {
        for code in 1..=6 {
            let v = RoadOption::one_hot(code);
            assert_eq!(v.iter().sum::<f32>(), 1.0);
            assert_eq!(v[code as usize - 1], 1.0);
        }
        for code in [-1, 0, 7, 42] {
            assert_eq!(RoadOption::one_hot(code), [0.0, 0.0, 0.0, 1.0, 0.0, 0.0], "code {code}");
        }
        for o in RoadOption::ALL {
            assert_eq!(RoadOption::from_code(o.code()), Some(o));
        }
        assert_eq!(RoadOption::from_code(0), None);
    }

    #[test]
    fn parses_names_and_codes_and_names_what_it_refuses() {
        for o in RoadOption::ALL {
            assert_eq!(o.name().parse::<RoadOption>(), Ok(o));
            assert_eq!(o.code().to_string().parse::<RoadOption>(), Ok(o));
            // serde and the parser agree on the names.
            assert_eq!(serde_json::to_string(&o).unwrap(), format!("\"{}\"", o.name()));
        }
        assert_eq!("LEFT".parse::<RoadOption>(), Ok(RoadOption::Left));
        for bad in ["0", "7", "north", ""] {
            let e = bad.parse::<RoadOption>().unwrap_err();
            assert!(e.contains(&format!("`{bad}`")) && e.contains("lane_follow"), "{e}");
        }
    }

    #[test]
    fn turns_by_heading_change() {
        let deg = |d: f64| d.to_radians();
        assert_eq!(RoadOption::of_turn(deg(0.0), deg(90.0)), RoadOption::Left);
        assert_eq!(RoadOption::of_turn(deg(0.0), deg(-90.0)), RoadOption::Right);
        assert_eq!(RoadOption::of_turn(deg(0.0), deg(30.0)), RoadOption::Straight);
        assert_eq!(RoadOption::of_turn(deg(0.0), deg(-34.0)), RoadOption::Straight);
        // Across ±180°: heading 170° to −100° is a 90° left turn.
        assert_eq!(RoadOption::of_turn(deg(170.0), deg(-100.0)), RoadOption::Left);
        assert_eq!(RoadOption::of_turn(deg(-170.0), deg(100.0)), RoadOption::Right);
    }

    /// A straight road with a left turn: points at 0, 30 (LANEFOLLOW), the junction's entry at 55 (LEFT) and its
    /// exit at 70 (LANEFOLLOW), then 100. Driving along it, the command is LEFT only while the target is the exit;
    /// the next command is the current target's option.
    #[test]
    fn the_command_is_the_previous_target_points_option() {
        use RoadOption::*;
        let pts: Vec<([f64; 2], RoadOption)> =
            vec![([0.0, 0.0], LaneFollow), ([30.0, 0.0], LaneFollow), ([55.0, 0.0], Left), ([70.0, 0.0], LaneFollow), ([100.0, 0.0], LaneFollow)];
        let mut route: VecDeque<_> = pts.iter().copied().collect();
        let mut cmds = Commands::default();
        let mut seen = vec![];
        for x in 0..=95 {
            let ego = [x as f64, 0.0];
            let (tp, opt) = route_target(&mut route, |p| p.0, ego, 7.5, 50.0).unwrap();
            let next = route.get(2).map_or(opt, |p| p.1);
            cmds.update(tp, opt, next);
            if seen.last().map(|s: &(f64, RoadOption, RoadOption)| s.0) != Some(tp[0]) {
                seen.push((tp[0], cmds.command(), cmds.next_command()));
            }
        }
        assert_eq!(
            seen,
            vec![
                (30.0, LaneFollow, LaneFollow),
                (55.0, LaneFollow, Left),
                (70.0, Left, LaneFollow),
                (100.0, LaneFollow, LaneFollow),
            ]
        );
    }
}
