//! The one place where REP-103 and the CARLA frame meet.
//!
//! - ROS side, REP-103 `base_link`: x forward, y **left**, z up; yaw positive counter-clockwise (to the left).
//! - TF++ / model side, CARLA ego frame: x forward, y **right**, z up; yaw positive to the right.
//!
//! Both share the origin (the ego reference point on the ground) and x and z; only y (and so yaw) flips.
//! The types carry the frame so a value cannot silently cross the boundary unconverted.
use serde::{Deserialize, Serialize};

/// A 2-D point in REP-103 `base_link` (x forward, y left), metres.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct XyRos {
    pub x: f32,
    pub y: f32,
}

/// A 2-D point in the CARLA ego frame (x forward, y right), metres.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct XyCarla {
    pub x: f32,
    pub y: f32,
}

impl From<XyRos> for XyCarla {
    fn from(p: XyRos) -> Self {
        Self { x: p.x, y: -p.y }
    }
}

impl From<XyCarla> for XyRos {
    fn from(p: XyCarla) -> Self {
        Self { x: p.x, y: -p.y }
    }
}

impl XyCarla {
    pub fn as_array(self) -> [f32; 2] {
        [self.x, self.y]
    }
}

/// A CARLA-frame (x, y) pair as REP-103 (x, y): for waypoint arrays that leave the model.
#[inline]
pub fn carla_xy_to_ros(p: [f32; 2]) -> [f32; 2] {
    [p[0], -p[1]]
}

/// Yaw / heading angles flip sign between the frames (degrees or radians alike).
pub fn yaw_carla_to_ros(yaw: f64) -> f64 {
    -yaw
}

/// A 3-D point in the CARLA ego frame; what the BEV histogram consumes.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PointCarla {
    pub x: f32,
    pub y: f32,
    pub z: f32,
}

/// REP-103 base_link (x, y, z) → CARLA ego frame.
#[inline]
pub fn ros_to_carla_point(x: f32, y: f32, z: f32) -> PointCarla {
    PointCarla { x, y: -y, z }
}

/// A CARLA ego-frame (x, y, z) point as REP-103 (x, y, z): the training cache hands points to the node's LiDAR
/// preprocessing in the frame a PointCloud2 carries.
#[inline]
pub fn carla_xyz_to_ros(p: [f32; 3]) -> [f32; 3] {
    [p[0], -p[1], p[2]]
}

/// A point of the simulator's right-handed (REP-103-like) world or ego frame in TF++'s CARLA convention (y
/// mirrored): what the dataset writer stores.
#[inline]
pub fn ros_xy_to_carla_f64(p: [f64; 2]) -> [f64; 2] {
    [p[0], -p[1]]
}

/// A CARLA-convention point (x, y) in the simulator's right-handed frame (y mirrored): BEV pixels into the world.
#[inline]
pub fn carla_xy_to_ros_f64(p: [f64; 2]) -> [f64; 2] {
    [p[0], -p[1]]
}

/// [`ros_xy_to_carla_f64`] for (x, y, z).
#[inline]
pub fn ros_xyz_to_carla_f64(p: [f64; 3]) -> [f64; 3] {
    [p[0], -p[1], p[2]]
}

/// CARLA (x, y, z) → REP-103, in f64; `const`, for rig constants.
#[inline]
pub const fn carla_xyz_to_ros_f64(p: [f64; 3]) -> [f64; 3] {
    [p[0], -p[1], p[2]]
}

/// Yaw / heading angles flip sign between the frames, REP-103 → CARLA.
pub fn yaw_ros_to_carla(yaw: f64) -> f64 {
    -yaw
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn left_in_ros_is_negative_y_in_carla() {
        // A target 10 m ahead and 5 m to the LEFT.
        let c: XyCarla = XyRos { x: 10.0, y: 5.0 }.into();
        assert_eq!(c, XyCarla { x: 10.0, y: -5.0 });
        let back: XyRos = c.into();
        assert_eq!(back, XyRos { x: 10.0, y: 5.0 });
        assert_eq!(ros_to_carla_point(1.0, 2.0, 3.0), PointCarla { x: 1.0, y: -2.0, z: 3.0 });
        assert_eq!(yaw_carla_to_ros(30.0), -30.0);
        assert_eq!(carla_xy_to_ros([10.0, -5.0]), [10.0, 5.0]);
        assert_eq!(carla_xyz_to_ros([10.0, -5.0, 1.0]), [10.0, 5.0, 1.0]);
        assert_eq!(ros_xy_to_carla_f64([10.0, 5.0]), [10.0, -5.0]);
        assert_eq!(carla_xy_to_ros_f64([10.0, -5.0]), [10.0, 5.0]);
        assert_eq!(ros_xyz_to_carla_f64([10.0, 5.0, 1.0]), [10.0, -5.0, 1.0]);
        assert_eq!(yaw_ros_to_carla(30.0), -30.0);
    }
}
