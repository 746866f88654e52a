//! TF++ BEV semantic labels (`bev_semantics/%04d.png`, `tfpp.md` §7 and §9): 256 × 256 class ids at 4 px/m around
//! the ego, in the LiDAR histogram's orientation (row ↔ CARLA y, row 0 = 32 m to the left; column ↔ x, column 0 =
//! 32 m behind). The classes are TF++'s 11: 0 unlabeled, 1 road, 2 sidewalk, 3 lane markings, 4 broken lane
//! markings, 5 stop sign, 6/7/8 traffic light green/yellow/red, 9 vehicle, 10 walker. Lights and stop signs are
//! painted where they act, on the stop line of their approach lane (roach paints their trigger areas there).
use super::dynamics::LightState;
use super::geometry::{Class, EgoPose};
use super::town::Ground;
use super::world::{World, CAR_HALF, WALKER_HALF};

use crate::dataset::{bev_pixel_center, BEV_HALF_M as HALF_M, BEV_PIXELS_PER_METER as PIXELS_PER_METER, BEV_SIDE as SIDE};
use crate::frames::{carla_xy_to_ros_f64, ros_xy_to_carla_f64};

/// Extra half width (m) of the painted markings, so that a 0.16 m line covers a row of 0.25 m pixels.
const MARKING_WIDEN: f64 = 0.12;
use super::scoring::STOP_AREA_M;



/// The world point at the centre of BEV pixel (row, col) of an ego at `pose`.
fn pixel_world(pose: &EgoPose, row: usize, col: usize) -> [f64; 2] {
    let [x, y] = carla_xy_to_ros_f64(bev_pixel_center(row, col));
    let p = pose.to_world([x, y, 0.0]);
    [p.x, p.y]
}

/// Paint `class` into every pixel whose centre lies in the oriented rectangle (world centre, heading, half length
/// and half width).
fn paint_rect(bev: &mut [u8], pose: &EgoPose, c: [f64; 2], yaw: f64, half: [f64; 2], class: u8) {
    let q = pose.to_ego(&nalgebra::Point3::new(c[0], c[1], 0.0));
    let rel = yaw - pose.yaw;
    let (s, co) = rel.sin_cos();
    // Axis-aligned bound in the ego frame (REP-103), then the exact test per pixel centre.
    let r = half[0] * co.abs() + half[1] * s.abs();
    let r_y = half[0] * s.abs() + half[1] * co.abs();
    let to_px = |v: f64| ((v + HALF_M) * PIXELS_PER_METER).floor();
    let (c0, c1) = (to_px(q[0] - r).max(0.0), to_px(q[0] + r).min(SIDE as f64 - 1.0));
    let y_carla = ros_xy_to_carla_f64([q[0], q[1]])[1];
    let (r0, r1) = (to_px(y_carla - r_y).max(0.0), to_px(y_carla + r_y).min(SIDE as f64 - 1.0));
    if c0 > c1 || r0 > r1 {
        return;
    }
    for row in r0 as usize..=r1 as usize {
        for col in c0 as usize..=c1 as usize {
            let [px, py] = carla_xy_to_ros_f64(bev_pixel_center(row, col));
            let (x, y) = (px - q[0], py - q[1]);
            if (co * x + s * y).abs() <= half[0] && (-s * x + co * y).abs() <= half[1] {
                bev[row * SIDE + col] = class;
            }
        }
    }
}

/// The BEV semantic label of the world around an ego at `pose` (row-major, SIDE × SIDE class ids).
pub fn bev_semantics(world: &World, pose: &EgoPose) -> Vec<u8> {
    let town = &world.town;
    let ground = town.ground_class(MARKING_WIDEN);
    let mut bev = vec![0u8; SIDE * SIDE];
    for row in 0..SIDE {
        for col in 0..SIDE {
            let p = pixel_world(pose, row, col);
            bev[row * SIDE + col] = match ground(p[0], p[1]) {
                Ground::Grass => 0,
                Ground::Road => 1,
                Ground::Sidewalk => 2,
                Ground::LaneEdge => 3,
                Ground::CentreDash => 4,
            };
        }
    }
    // Stop-line areas: the approach lane (right of the centre line), STOP_AREA_M back from where a route enters the
    // junction (`world::junction_entries`: road half width + 2.5 m from the node).
    let (hw, lw) = (town.road_half_width(), town.cfg.lane_width);
    let approach = |n: usize, k: usize| town.approach_point(n, k, hw + 2.5 + STOP_AREA_M / 2.0, lw / 2.0);
    for &(n, _, k) in &town.stop_signs {
        let (c, yaw) = approach(n, k);
        paint_rect(&mut bev, pose, c, yaw, [STOP_AREA_M / 2.0, lw / 2.0], 5);
    }
    for &(n, _, k) in &town.lights {
        let (c, yaw) = approach(n, k);
        let class = match world.light(n, k) {
            LightState::Green => 6,
            LightState::Yellow => 7,
            LightState::Red => 8,
        };
        paint_rect(&mut bev, pose, c, yaw, [STOP_AREA_M / 2.0, lw / 2.0], class);
    }
    for b in town.boxes.iter().filter(|b| b.class == Class::Vehicle) {
        paint_rect(&mut bev, pose, [b.center[0], b.center[1]], b.yaw, [b.half[0], b.half[1]], 9);
    }
    for v in &world.vehicles {
        let (p, yaw) = v.pose();
        paint_rect(&mut bev, pose, p, yaw, [CAR_HALF[0], CAR_HALF[1]], 9);
    }
    for w in &world.walkers {
        paint_rect(&mut bev, pose, w.position(), 0.0, [WALKER_HALF[0], WALKER_HALF[1]], 10);
    }
    bev
}


#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::town::{Town, TownConfig};

    #[test]
    fn boxes_land_where_the_lidar_histogram_puts_their_points() {
        // A straight E–W road; ego at the origin heading +x (east). A parked car 10 m ahead and 5 m to the LEFT
        // (REP-103 y = +5, CARLA y = −5): tfpp.md §3 puts CARLA (10, −5) at row 108, col 168.
        let cfg = TownConfig { seed: 0, ..Default::default() };
        let mut town = Town::from_graph(cfg, vec![[-200.0, 0.0], [200.0, 0.0]], vec![(0, 1)], &[0.0]);
        town.boxes.push(crate::sim::geometry::Box3 { center: [10.0, 5.0, 0.75], half: [1.0, 0.5, 0.75], yaw: 0.0, color: [0; 3], class: Class::Vehicle });
        let world = World::new(town, 0, 0, &[0, 1], 1);
        let pose = EgoPose { x: 0.0, y: 0.0, yaw: 0.0 };
        let bev = bev_semantics(&world, &pose);
        assert_eq!(bev[108 * SIDE + 168], 9);
        // Its 2 m × 1 m footprint covers 8 columns × 4 rows exactly: cols 164..=171, rows 106..=109.
        let cars: Vec<(usize, usize)> = (0..SIDE * SIDE).filter(|&i| bev[i] == 9).map(|i| (i / SIDE, i % SIDE)).collect();
        assert_eq!(cars.len(), 32, "{cars:?}");
        assert!(cars.iter().all(|&(r, c)| (106..=109).contains(&r) && (164..=171).contains(&c)));
        // Nothing at the mirror position (5 m to the right).
        assert_ne!(bev[148 * SIDE + 168], 9);
        // Road (half width 6 m) along the ego row band, sidewalk beyond it, grass beyond that.
        assert_eq!(bev[132 * SIDE + 200], 1, "1.1 m right: the lane");
        assert_eq!(bev[(128 + 4 * 7) * SIDE + 200], 2, "7 m right: sidewalk (6..8.5 m)");
        assert_eq!(bev[(128 - 4 * 10) * SIDE + 200], 0, "10 m left: grass");
        // The solid lane edges at ±3.5 m and the dashed centre line are painted.
        assert_eq!(bev[(128 + 14) * SIDE + 200], 3);
        assert!((0..SIDE).any(|c| bev[127 * SIDE + c] == 4) && (0..SIDE).any(|c| bev[127 * SIDE + c] == 1));
    }

    #[test]
    fn a_turned_ego_sees_the_same_scene_turned() {
        // Ego heading north (+y); a car 10 m north and 5 m west of it is 10 m ahead and 5 m left: row 108, col 168.
        let cfg = TownConfig { seed: 0, ..Default::default() };
        let mut town = Town::from_graph(cfg, vec![[0.0, -200.0], [0.0, 200.0]], vec![(0, 1)], &[0.0]);
        town.boxes.push(crate::sim::geometry::Box3 { center: [-5.0, 10.0, 0.75], half: [1.0, 0.5, 0.75], yaw: std::f64::consts::FRAC_PI_2, color: [0; 3], class: Class::Vehicle });
        let world = World::new(town, 0, 0, &[0, 1], 1);
        let bev = bev_semantics(&world, &EgoPose { x: 0.0, y: 0.0, yaw: std::f64::consts::FRAC_PI_2 });
        let cars: Vec<(usize, usize)> = (0..SIDE * SIDE).filter(|&i| bev[i] == 9).map(|i| (i / SIDE, i % SIDE)).collect();
        assert_eq!(cars.len(), 32);
        assert!(cars.iter().all(|&(r, c)| (106..=109).contains(&r) && (164..=171).contains(&c)), "{cars:?}");
    }

}
