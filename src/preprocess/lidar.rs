//! Point cloud → TF++ LiDAR BEV histogram (`tfpp.md` §3).
//!
//! Steps: decode x/y/z from any PointCloud2-like layout → sensor frame to REP-103 `base_link` with the configured
//! extrinsics → (optionally) merge the previous half sweep, moved into the current ego pose → convert to the CARLA
//! ego frame (the one frame conversion) → 256 × 256 histogram of points above 0.2 m, clipped at 5, divided by 5.
use super::error::PreprocessError;
use crate::frames::{ros_to_carla_point, PointCarla};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// Larger clouds are rejected as malformed (a 64-beam 10 Hz sweep is ~60k points).
pub const MAX_POINTS: u64 = 2_000_000;

/// `sensor_msgs/PointField` datatypes we decode for x/y/z.
pub const FLOAT32: u8 = 7;
pub const FLOAT64: u8 = 8;

#[derive(Debug, Clone, PartialEq)]
pub struct PointField {
    pub name: String,
    pub offset: u32,
    pub datatype: u8,
    pub count: u32,
}

/// A borrowed view of a PointCloud2 buffer.
#[derive(Debug, Clone, Copy)]
pub struct CloudView<'a> {
    pub width: u32,
    pub height: u32,
    pub point_step: u32,
    pub row_step: u32,
    pub fields: &'a [PointField],
    pub is_bigendian: bool,
    pub data: &'a [u8],
}

#[derive(Debug, Clone, Copy)]
struct Axis {
    offset: usize,
    f64: bool,
}

impl<'a> CloudView<'a> {
    /// One row of `data.len() / point_step` little-endian points laid out as `fields` say: how every in-process
    /// producer (files, the scene, the simulator, the training cache) hands points over.
    pub fn unorganized(fields: &'a [PointField], point_step: u32, data: &'a [u8]) -> Self {
        let n = data.len() as u32 / point_step.max(1);
        Self { width: n, height: 1, point_step, row_step: point_step * n, fields, is_bigendian: false, data }
    }
}

impl CloudView<'_> {
    fn axis(&self, name: &'static str) -> Result<Axis, PreprocessError> {
        let f = self.fields.iter().find(|f| f.name == name).ok_or(PreprocessError::MissingField(name))?;
        let (size, is64) = match f.datatype {
            FLOAT32 => (4, false),
            FLOAT64 => (8, true),
            dt => return Err(PreprocessError::UnsupportedFieldType { field: name, datatype: dt }),
        };
        if f.offset as u64 + size > self.point_step as u64 {
            return Err(PreprocessError::FieldOutOfBounds { field: name, offset: f.offset, point_step: self.point_step });
        }
        Ok(Axis { offset: f.offset as usize, f64: is64 })
    }

    /// Check the layout (fields, steps, sizes) without decoding any point.
    pub fn validate(&self) -> Result<(), PreprocessError> {
        self.axes().map(|_| ())
    }

    fn axes(&self) -> Result<[Axis; 3], PreprocessError> {
        let n = self.width as u64 * self.height as u64;
        if n == 0 {
            return Err(PreprocessError::ZeroSize);
        }
        if n > MAX_POINTS {
            return Err(PreprocessError::TooLarge { what: "point count", value: n, max: MAX_POINTS });
        }
        let axes = [self.axis("x")?, self.axis("y")?, self.axis("z")?];
        let min_row = self.width as u64 * self.point_step as u64;
        if (self.row_step as u64) < min_row {
            return Err(PreprocessError::StepTooSmall { step: self.row_step as u64, min: min_row });
        }
        let need = self.row_step as u64 * self.height as u64;
        if (self.data.len() as u64) < need {
            return Err(PreprocessError::DataTooShort { len: self.data.len() as u64, need });
        }
        Ok(axes)
    }
}

#[inline]
fn read_axis(p: &[u8], a: Axis, big: bool) -> f32 {
    if a.f64 {
        let b: [u8; 8] = p[a.offset..a.offset + 8].try_into().unwrap();
        (if big { f64::from_be_bytes(b) } else { f64::from_le_bytes(b) }) as f32
    } else {
        let b: [u8; 4] = p[a.offset..a.offset + 4].try_into().unwrap();
        if big {
            f32::from_be_bytes(b)
        } else {
            f32::from_le_bytes(b)
        }
    }
}

/// Sensor → `base_link` (REP-103) mount pose: translation in metres, roll/pitch/yaw in radians.
/// The default is the TF++ rig's LiDAR (2.5 m above the ego origin) expressed as a REP-103 sensor frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Extrinsics {
    pub translation: [f64; 3],
    pub rpy: [f64; 3],
}

impl Default for Extrinsics {
    fn default() -> Self {
        Self { translation: [0.0, 0.0, 2.5], rpy: [0.0, 0.0, 0.0] }
    }
}

impl Extrinsics {
    pub fn isometry(&self) -> Isometry3<f32> {
        let [x, y, z] = self.translation.map(|v| v as f32);
        let [r, p, yw] = self.rpy.map(|v| v as f32);
        Isometry3::from_parts(Translation3::new(x, y, z), UnitQuaternion::from_euler_angles(r, p, yw))
    }
}

/// BEV histogram settings; defaults are TF++'s.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BevConfig {
    /// Half side of the square grid, metres (grid is [−32, 32]²).
    pub half_extent_m: f32,
    pub pixels_per_meter: f32,
    /// Only points strictly above this height (ego frame, metres) are counted.
    pub split_height_m: f32,
    /// Points at or above this height are dropped.
    pub max_height_m: f32,
    /// Counts are clipped at this and divided by it.
    pub hist_max_per_pixel: f32,
}

impl Default for BevConfig {
    fn default() -> Self {
        Self { half_extent_m: 32.0, pixels_per_meter: 4.0, split_height_m: 0.2, max_height_m: 100.0, hist_max_per_pixel: 5.0 }
    }
}

impl BevConfig {
    pub fn side(&self) -> usize {
        (2.0 * self.half_extent_m * self.pixels_per_meter).round() as usize
    }

    /// (row, col) of a CARLA ego point: row ↔ y (lateral, row 0 = y −32, the left), col ↔ x (col 0 = x −32,
    /// behind). numpy `histogramdd` bins: half-open except the last, which includes its upper edge.
    pub fn cell(&self, p: PointCarla) -> Option<(usize, usize)> {
        let n = self.side();
        let bin = |v: f32| -> Option<usize> {
            let u = (v + self.half_extent_m) * self.pixels_per_meter;
            if !(u >= 0.0) || u > n as f32 {
                return None;
            }
            Some((u.floor() as usize).min(n - 1))
        };
        Some((bin(p.y)?, bin(p.x)?))
    }
}

/// A planar pose in the odometry frame (REP-103: yaw counter-clockwise), for realigning the previous sweep.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Pose2 {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
}

impl Pose2 {
    fn isometry(&self) -> Isometry3<f32> {
        Isometry3::from_parts(Translation3::new(self.x as f32, self.y as f32, 0.0), UnitQuaternion::from_axis_angle(&Vector3::z_axis(), self.yaw as f32))
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct CloudStats {
    pub points_in: usize,
    /// NaN or Inf coordinates, dropped.
    pub non_finite: usize,
    /// Points from the previous half sweep that were merged in.
    pub merged_previous: usize,
    /// Points counted in the histogram (inside the grid, above the split height).
    pub binned: usize,
    /// Points of this sweep in TF++'s creep safety box ahead of the bumper ([`in_safety_box`]).
    pub safety_box: usize,
    /// Points of this sweep and the previous one in the box mirrored behind the rear bumper
    /// ([`in_rear_box`]): both halves, since either may be the one that looks back.
    pub rear_box: usize,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct LidarConfig {
    pub extrinsics: Extrinsics,
    pub bev: BevConfig,
    /// Concatenate the previous half sweep (10 Hz LiDAR at 20 Hz ticks), as TF++ does.
    pub merge_previous_sweep: bool,
}

impl Default for LidarConfig {
    fn default() -> Self {
        Self { extrinsics: Extrinsics::default(), bev: BevConfig::default(), merge_previous_sweep: false }
    }
}

/// Stateful LiDAR preprocessor: reuses its buffers and remembers the previous sweep.
#[derive(Debug)]
pub struct LidarPreprocessor {
    cfg: LidarConfig,
    sensor_to_base: Isometry3<f32>,
    current: Vec<Point3<f32>>,
    previous: Vec<Point3<f32>>,
    previous_pose: Option<Pose2>,
    bev: Vec<f32>,
}

impl LidarPreprocessor {
    pub fn new(cfg: LidarConfig) -> Self {
        let n = cfg.bev.side();
        Self { sensor_to_base: cfg.extrinsics.isometry(), cfg, current: Vec::new(), previous: Vec::new(), previous_pose: None, bev: vec![0.0; n * n] }
    }

    /// The sensor's mount in `base_link` for the clouds from now on (e.g. from TF), instead of the configured
    /// extrinsics.
    pub fn set_sensor_to_base(&mut self, sensor_to_base: Isometry3<f32>) {
        self.sensor_to_base = sensor_to_base;
    }

    pub fn config(&self) -> &LidarConfig {
        &self.cfg
    }

    /// Decode a cloud into `base_link` points (REP-103), dropping and counting non-finite ones.
    fn decode(&mut self, cloud: &CloudView) -> Result<CloudStats, PreprocessError> {
        let axes = cloud.axes()?;
        let mut stats = CloudStats::default();
        self.current.clear();
        self.current.reserve(cloud.width as usize * cloud.height as usize);
        for r in 0..cloud.height as usize {
            let row = &cloud.data[r * cloud.row_step as usize..];
            for c in 0..cloud.width as usize {
                let p = &row[c * cloud.point_step as usize..][..cloud.point_step as usize];
                let [x, y, z] = axes.map(|a| read_axis(p, a, cloud.is_bigendian));
                stats.points_in += 1;
                if !(x.is_finite() && y.is_finite() && z.is_finite()) {
                    stats.non_finite += 1;
                    continue;
                }
                self.current.push(self.sensor_to_base * Point3::new(x, y, z));
            }
        }
        Ok(stats)
    }

    /// A cloud's finite points in `base_link` (REP-103), as the BEV histogram sees them.
    pub fn base_points(&mut self, cloud: &CloudView) -> Result<&[Point3<f32>], PreprocessError> {
        self.decode(cloud)?;
        Ok(&self.current)
    }

    /// The BEV histogram (side × side, row-major) for one sweep. `pose` is the ego pose in the odometry frame;
    /// it is only needed when merging the previous sweep.
    pub fn process(&mut self, cloud: &CloudView, pose: Option<Pose2>) -> Result<(&[f32], CloudStats), PreprocessError> {
        let mut stats = self.decode(cloud)?;
        let merge = self.cfg.merge_previous_sweep;
        self.bev.iter_mut().for_each(|v| *v = 0.0);
        let mut binned = 0;
        {
            let cfg = self.cfg.bev;
            let side = cfg.side();
            let mut add = |p: &Point3<f32>| {
                let q = ros_to_carla_point(p.x, p.y, p.z);
                if q.z > cfg.split_height_m && q.z < cfg.max_height_m {
                    if let Some((r, c)) = cfg.cell(q) {
                        self.bev[r * side + c] += 1.0;
                        binned += 1;
                    }
                }
            };
            self.current.iter().for_each(&mut add);
            stats.safety_box = self.current.iter().filter(|p| in_safety_box(p.x, p.y, p.z)).count();
            stats.rear_box = self.current.iter().chain(&self.previous).filter(|p| in_rear_box(p.x, p.y, p.z)).count();
            if merge {
                if let (Some(prev_pose), Some(now)) = (self.previous_pose, pose) {
                    // p_now = T_now⁻¹ · T_prev · p_prev (exact rigid motion between the two ego poses).
                    let rel = now.isometry().inverse() * prev_pose.isometry();
                    for p in &self.previous {
                        add(&(rel * p));
                    }
                    stats.merged_previous = self.previous.len();
                }
            }
        }
        stats.binned = binned;
        let max = self.cfg.bev.hist_max_per_pixel;
        self.bev.iter_mut().for_each(|v| *v = v.min(max) / max);
        if merge {
            std::mem::swap(&mut self.previous, &mut self.current);
            self.previous_pose = pose;
        }
        Ok((&self.bev, stats))
    }
}

/// Describe a packed xyz float32 buffer (e.g. from a file) as PointCloud2 fields.
pub fn xyz_f32_fields() -> Vec<PointField> {
    ["x", "y", "z"].iter().enumerate().map(|(i, n)| PointField { name: n.to_string(), offset: 4 * i as u32, datatype: FLOAT32, count: 1 }).collect()
}

/// Fields of 16-byte x, y, z, intensity float32 points (carla-ros-bridge's LiDAR layout), as [`pack_xyzi`] packs them.
pub fn xyzi_fields() -> Vec<PointField> {
    ["x", "y", "z", "intensity"].iter().enumerate().map(|(i, n)| PointField { name: n.to_string(), offset: 4 * i as u32, datatype: FLOAT32, count: 1 }).collect()
}

/// Little-endian bytes of x, y, z, intensity points, laid out as [`xyzi_fields`].
pub fn pack_xyzi(points: &[[f32; 4]]) -> Vec<u8> {
    points.iter().flat_map(|p| p.iter().flat_map(|v| v.to_le_bytes())).collect()
}

/// TF++'s creep safety box in `base_link` (x ∈ (2.45, 4.95), |y| < 0.85, z ∈ (0.5, 1.5)): a point here cancels TF++'s creep
/// (the counts go to the planner in [`CloudStats`]).
pub fn in_safety_box(x: f32, y: f32, z: f32) -> bool {
    x > 2.45 && x < 4.95 && y.abs() < 0.85 && z > 0.5 && z < 1.5
}

/// The safety box mirrored behind the rear bumper: a point here stops a back-off.
pub fn in_rear_box(x: f32, y: f32, z: f32) -> bool {
    in_safety_box(-x, y, z)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_creep_boxes_by_hand() {
        assert!(in_safety_box(3.0, 0.5, 1.0) && !in_safety_box(3.0, 1.0, 1.0) && !in_safety_box(6.0, 0.0, 1.0) && !in_safety_box(3.0, 0.0, 0.2));
        assert!(in_rear_box(-3.0, 0.5, 1.0) && !in_rear_box(3.0, 0.5, 1.0) && !in_rear_box(-6.0, 0.0, 1.0));
    }

    fn cloud_f32(points: &[[f32; 3]]) -> Vec<u8> {
        points.iter().flat_map(|p| p.iter().flat_map(|v| v.to_le_bytes())).collect()
    }

    fn one_point_bev(pre: &mut LidarPreprocessor, data: &[u8], fields: &[PointField], step: u32, big: bool) -> (Vec<f32>, CloudStats) {
        let n = data.len() as u32 / step;
        let view = CloudView { width: n, height: 1, point_step: step, row_step: step * n, fields, is_bigendian: big, data };
        let (b, s) = pre.process(&view, None).unwrap();
        (b.to_vec(), s)
    }

    fn nonzero(bev: &[f32]) -> Vec<(usize, usize, f32)> {
        bev.iter().enumerate().filter(|(_, v)| **v != 0.0).map(|(i, v)| (i / 256, i % 256, *v)).collect()
    }

    #[test]
    fn tfpp_pixel_of_an_asymmetric_point() {
        // tfpp.md §3: CARLA ego (x=10, y=−5) → row 108, col 168. In REP-103 that point is y = +5 (left).
        // Sensor at z 2.5 with identity rotation, so sensor z = 1.0 − 2.5 puts it 1 m above ground.
        let mut pre = LidarPreprocessor::new(LidarConfig::default());
        let data = cloud_f32(&[[10.0, 5.0, -1.5]]);
        let (bev, stats) = one_point_bev(&mut pre, &data, &xyz_f32_fields(), 12, false);
        assert_eq!(nonzero(&bev), vec![(108, 168, 0.2)]);
        assert_eq!(stats.binned, 1);
    }

    #[test]
    fn counts_clip_at_five_and_ground_is_dropped() {
        let mut pre = LidarPreprocessor::new(LidarConfig { extrinsics: Extrinsics { translation: [0.0; 3], rpy: [0.0; 3] }, ..Default::default() });
        let mut pts = vec![[0.1f32, 0.1, 1.0]; 7]; // 7 hits in one cell → 5/5 = 1.0
        pts.push([3.0, 0.0, 0.2]); // exactly at the split height: ground
        pts.push([3.0, 0.0, 0.1]);
        pts.push([40.0, 0.0, 1.0]); // outside ±32 m
        pts.push([0.1, -0.1, 1.0]); // 0.1 m to the right (REP-103 y −0.1 → CARLA y +0.1): row 128
        let (bev, stats) = one_point_bev(&mut pre, &cloud_f32(&pts), &xyz_f32_fields(), 12, false);
        // (x=0.1, y_carla=−0.1) → col 128, row 127; (x=0.1, y_carla=+0.1) → row 128.
        assert_eq!(nonzero(&bev), vec![(127, 128, 1.0), (128, 128, 0.2)]);
        assert_eq!(stats.binned, 8);
        // Upper grid edge is inclusive (numpy histogramdd).
        assert_eq!(BevConfig::default().cell(PointCarla { x: 32.0, y: -32.0, z: 1.0 }), Some((0, 255)));
        assert_eq!(BevConfig::default().cell(PointCarla { x: 32.01, y: 0.0, z: 1.0 }), None);
    }

    #[test]
    fn float64_big_endian_padding_and_extra_fields() {
        // Layout: intensity f32 @0, pad, z f64 @8, x f64 @16, y f64 @24, ring u16 @32, pad → point_step 40.
        let fields = vec![
            PointField { name: "intensity".into(), offset: 0, datatype: FLOAT32, count: 1 },
            PointField { name: "z".into(), offset: 8, datatype: FLOAT64, count: 1 },
            PointField { name: "x".into(), offset: 16, datatype: FLOAT64, count: 1 },
            PointField { name: "y".into(), offset: 24, datatype: FLOAT64, count: 1 },
            PointField { name: "ring".into(), offset: 32, datatype: 4, count: 1 },
        ];
        for big in [false, true] {
            let mut p = vec![0xABu8; 40];
            let put = |p: &mut Vec<u8>, off: usize, v: f64| {
                p[off..off + 8].copy_from_slice(&if big { v.to_be_bytes() } else { v.to_le_bytes() })
            };
            put(&mut p, 8, -1.5);
            put(&mut p, 16, 10.0);
            put(&mut p, 24, 5.0);
            let mut pre = LidarPreprocessor::new(LidarConfig::default());
            let (bev, _) = one_point_bev(&mut pre, &p, &fields, 40, big);
            assert_eq!(nonzero(&bev), vec![(108, 168, 0.2)], "big-endian {big}");
        }
    }

    #[test]
    fn extrinsics_rotate_into_base_link() {
        // A sensor yawed +90° (looking left): a point 5 m along its x axis is 5 m to the LEFT of base_link.
        let ext = Extrinsics { translation: [0.0, 0.0, 2.5], rpy: [0.0, 0.0, std::f64::consts::FRAC_PI_2] };
        let mut pre = LidarPreprocessor::new(LidarConfig { extrinsics: ext, ..Default::default() });
        let (bev, _) = one_point_bev(&mut pre, &cloud_f32(&[[5.0, 0.0, -1.5]]), &xyz_f32_fields(), 12, false);
        // base_link (0, +5) → CARLA (0, −5) → row (27·4)=108, col 128.
        assert_eq!(nonzero(&bev), vec![(108, 128, 0.2)]);
    }

    #[test]
    fn non_finite_points_are_dropped_and_counted() {
        let mut pre = LidarPreprocessor::new(LidarConfig::default());
        let pts = [[f32::NAN, 0.0, 0.0], [1.0, f32::INFINITY, 0.0], [10.0, 5.0, -1.5]];
        let (bev, stats) = one_point_bev(&mut pre, &cloud_f32(&pts), &xyz_f32_fields(), 12, false);
        assert_eq!(stats.non_finite, 2);
        assert_eq!(stats.points_in, 3);
        assert_eq!(nonzero(&bev).len(), 1);
    }

    #[test]
    fn malformed_clouds_are_errors() {
        let data = cloud_f32(&[[1.0, 2.0, 3.0]]);
        let f = xyz_f32_fields();
        let view = |w, step, row, fields: &[PointField], data: &[u8]| -> Result<(), PreprocessError> {
            let v = CloudView { width: w, height: 1, point_step: step, row_step: row, fields, is_bigendian: false, data };
            LidarPreprocessor::new(LidarConfig::default()).process(&v, None).map(|_| ())
        };
        assert!(matches!(view(2, 12, 24, &f, &data), Err(PreprocessError::DataTooShort { len: 12, need: 24 })));
        assert!(matches!(view(1, 12, 6, &f, &data), Err(PreprocessError::StepTooSmall { .. })));
        assert!(matches!(view(1, 8, 8, &f, &data), Err(PreprocessError::FieldOutOfBounds { field: "z", .. })));
        assert!(matches!(view(0, 12, 0, &f, &data), Err(PreprocessError::ZeroSize)));
        assert!(matches!(view(1, 12, 12, &f[..2], &data), Err(PreprocessError::MissingField("z"))));
        let mut bad = f.clone();
        bad[0].datatype = 4;
        assert!(matches!(view(1, 12, 12, &bad, &data), Err(PreprocessError::UnsupportedFieldType { field: "x", datatype: 4 })));
        assert!(matches!(view(3_000_000, 12, 36_000_000, &f, &data), Err(PreprocessError::TooLarge { .. })));
    }

    #[test]
    fn previous_sweep_is_moved_into_the_current_pose() {
        let cfg = LidarConfig { extrinsics: Extrinsics { translation: [0.0; 3], rpy: [0.0; 3] }, merge_previous_sweep: true, ..Default::default() };
        let mut pre = LidarPreprocessor::new(cfg);
        let f = xyz_f32_fields();
        let run = |pre: &mut LidarPreprocessor, pts: &[[f32; 3]], pose: Pose2| {
            let d = cloud_f32(pts);
            let v = CloudView { width: pts.len() as u32, height: 1, point_step: 12, row_step: 12 * pts.len() as u32, fields: &f, is_bigendian: false, data: &d };
            let (b, s) = pre.process(&v, Some(pose)).unwrap();
            (nonzero(b), s)
        };
        // Sweep 1 at the origin: a pole 10 m ahead, 0.5 m left, i.e. at world (10, 0.5).
        run(&mut pre, &[[10.0, 0.5, 1.0]], Pose2::default());
        // Sweep 2: the ego drove 2 m forward and turned 90° left. From (2, 0) facing world +y, the pole is 0.5 m
        // ahead and 8 m to the RIGHT → REP-103 (0.5, −8) → CARLA (0.5, +8).
        let (cells, stats) = run(&mut pre, &[[1.0, 0.0, 1.0]], Pose2 { x: 2.0, y: 0.0, yaw: std::f64::consts::FRAC_PI_2 });
        assert_eq!(stats.merged_previous, 1);
        // current (1, 0) → row 128, col 132; previous (0.5, +8) → row 160, col 130.
        assert_eq!(cells, vec![(128, 132, 0.2), (160, 130, 0.2)]);
    }
}
