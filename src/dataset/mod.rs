//! The TF++ dataset layout (`tfpp.md` §7), the one format the simulator writes and the trainer reads:
//! `Routes_*/<route>/{rgb, rgb_augmented, lidar, measurements, boxes, bev_semantics, bev_semantics_augmented}/%04d.*`
//! and `results.json.gz`, everything in TF++'s CARLA conventions (ego frame x forward, y right; yaw
//! clockwise-positive). [`writer`] writes the files, [`reader`] reads them back as training samples.
pub mod reader;
pub mod writer;

use std::path::{Path, PathBuf};

/// TF++'s loader skips the first `skip_first` = 10 saved frames.
pub const SKIP_FIRST: usize = 10;
/// Future frames per label: the planner's horizon, one saved frame (4 Hz) per waypoint.
pub const PRED_LEN: usize = crate::planning::HORIZON;
/// `results.json.gz`'s `meta.labels` of a route whose waypoint labels are expert rollouts (DAgger data).
pub const ROLLOUT_LABELS: &str = "expert_rollout";

/// BEV semantic labels (`bev_semantics/%04d.png`): `BEV_SIDE` × `BEV_SIDE` class ids at `BEV_PIXELS_PER_METER`
/// around the ego, in the LiDAR histogram's orientation (row ↔ CARLA y, row 0 = 32 m to the left; column ↔ x,
/// column 0 = 32 m behind), TF++'s 11 classes.
pub const BEV_SIDE: usize = 256;
pub const BEV_PIXELS_PER_METER: f64 = 4.0;
pub const BEV_CLASSES: usize = 11;

/// The TF++ camera rig: 1024 × 256 pixels, 110° horizontal field of view, mounted 1.5 m behind the ego origin and
/// 2 m up (CARLA ego frame).
pub const CAMERA_SIZE: [u32; 2] = [1024, 256];
pub const CAMERA_FOV_DEG: f64 = 110.0;
pub const CAMERA_POS: [f64; 3] = [-1.5, 0.0, 2.0];

/// Half the BEV grid's extent (m).
pub const BEV_HALF_M: f64 = BEV_SIDE as f64 / 2.0 / BEV_PIXELS_PER_METER;

/// The centre of BEV pixel (row, col) in the CARLA ego frame: [x forward, y right] (m).
pub fn bev_pixel_center(row: usize, col: usize) -> [f64; 2] {
    [-BEV_HALF_M + (col as f64 + 0.5) / BEV_PIXELS_PER_METER, -BEV_HALF_M + (row as f64 + 0.5) / BEV_PIXELS_PER_METER]
}

/// TF++'s `valid_bev_pixels`: the BEV pixels inside the camera's horizontal field of view (apex at the camera,
/// `cam_x` m along x). About 34.8 % of the grid for the TF++ rig (110°, x = −1.5 m).
pub fn camera_visible(fov_deg: f64, cam_x: f64) -> Vec<bool> {
    let t = (fov_deg.to_radians() / 2.0).tan();
    (0..BEV_SIDE * BEV_SIDE)
        .map(|i| {
            let [x, y] = bev_pixel_center(i / BEV_SIDE, i % BEV_SIDE);
            let x = x - cam_x;
            x > 0.0 && y.abs() <= t * x
        })
        .collect()
}

/// Where route `route_index` of town `town_seed` lives under a dataset root (the TF++ `Routes_*/<route>` layout).
pub fn route_dir(out: &Path, town_seed: u64, route_index: usize) -> PathBuf {
    out.join("synth").join(format!("Routes_town{town_seed:02}_Repetition0")).join(format!("town{town_seed:02}_route{route_index:03}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_camera_mask_covers_tfpps_share_of_the_grid() {
        let m = camera_visible(110.0, -1.5);
        let share = m.iter().filter(|&&v| v).count() as f64 / m.len() as f64;
        assert!((share - 0.348).abs() < 0.005, "{share}");
        // Ahead is visible, behind and 60° to the side are not.
        assert!(m[128 * BEV_SIDE + 200] && !m[128 * BEV_SIDE + 60] && !m[20 * BEV_SIDE + 140]);
    }
}
