//! The TF++ sensor rig (`tfpp.md` §1) by ray casting: a 1024×256, 110° pinhole RGB camera at (−1.5, 0, 2.0) and a
//! 64-beam LiDAR at (0, 0, 2.5) with +10°/−30° vertical FOV and 85 m range. Positions are REP-103 `base_link`.
use super::geometry::{Class, EgoPose, Scene};
use nalgebra::Vector3;
use rand::Rng;
use rand_distr::{Distribution, Normal};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    pub width: u32,
    pub height: u32,
    /// Horizontal field of view, degrees.
    pub fov_deg: f64,
    /// Mount position in base_link (x forward, y left, z up); looks along +x.
    pub pos: [f64; 3],
}

impl Default for Camera {
    fn default() -> Self {
        Self { width: 1024, height: 256, fov_deg: 110.0, pos: [-1.5, 0.0, 2.0] }
    }
}

/// Unit vector towards the sun (world frame), for Lambertian shading.
const SUN: [f64; 3] = [0.3, 0.2, 0.93];
const SKY: [u8; 3] = [135, 185, 235];
/// cos of a signal lamp's half beam angle (40°), and the colour of a lamp seen from outside its beam.
const LAMP_BEAM_COS: f64 = 0.766;
const LAMP_OFF: [u8; 3] = [35, 35, 35];

impl Camera {
    /// Focal length in pixels (square pixels): f = (W/2) / tan(fov/2).
    pub fn focal(&self) -> f64 {
        self.width as f64 / 2.0 / (self.fov_deg.to_radians() / 2.0).tan()
    }

    /// Pixel (u right, v down) of a base_link point, if it is in front of the camera.
    pub fn project(&self, p: [f64; 3]) -> Option<(f64, f64)> {
        let (x, y, z) = (p[0] - self.pos[0], p[1] - self.pos[1], p[2] - self.pos[2]);
        if x <= 1e-6 {
            return None;
        }
        let f = self.focal();
        Some((self.width as f64 / 2.0 - f * y / x, self.height as f64 / 2.0 - f * z / x))
    }

    /// Render the scene from `ego`: RGB8, row-major, `width × height × 3`.
    pub fn render(&self, scene: &Scene, ego: &EgoPose) -> Vec<u8> {
        let (w, h) = (self.width as usize, self.height as usize);
        let f = self.focal();
        let origin = ego.to_world(self.pos);
        let sun = Vector3::from(SUN).normalize();
        let (sy, cy) = ego.yaw.sin_cos();
        let mut img = vec![0u8; w * h * 3];
        for v in 0..h {
            let dz = -((v as f64 + 0.5) - h as f64 / 2.0) / f;
            for u in 0..w {
                // Camera ray through the pixel centre, in base_link axes, then rotated by the ego yaw.
                let dy = -((u as f64 + 0.5) - w as f64 / 2.0) / f;
                let dir = Vector3::new(cy - sy * dy, sy + cy * dy, dz).normalize();
                let px = &mut img[(v * w + u) * 3..][..3];
                match scene.raycast(&origin, &dir, 200.0) {
                    Some(hit) => {
                        // Signal lamps emit in a beam: lit (whatever the sun) within LAMP_BEAM of their facing, and
                        // dark like the housing outside it, so a car sees its own light and not the cross traffic's.
                        // A lamp's face looks back along its box's local −x (the approach it serves).
                        let lamp = hit.object.map(|i| &scene.boxes[i]).filter(|b| b.class == Class::TrafficLight);
                        let lit = lamp.is_some_and(|b| {
                            let face = Vector3::new(-b.yaw.cos(), -b.yaw.sin(), 0.0);
                            hit.normal.dot(&face) > 0.99 && -dir.dot(&face) > LAMP_BEAM_COS
                        });
                        let lamp = lamp.is_some();
                        let color = if lamp && !lit { LAMP_OFF } else { hit.color };
                        let shade = if lit { 1.0 } else { 0.45 + 0.55 * hit.normal.dot(&sun).max(0.0) };
                        let fog = (-hit.t / 250.0).exp();
                        for k in 0..3 {
                            px[k] = round_to_u8(color[k] as f64 * shade * fog + SKY[k] as f64 * (1.0 - fog));
                        }
                    }
                    None => px.copy_from_slice(&SKY),
                }
            }
        }
        img
    }
}

/// `x.round().clamp(0.0, 255.0) as u8` for x ≥ 0 (half away from zero), by truncation: `f64::round` is a libm call
/// on baseline x86-64, three per pixel.
#[inline]
fn round_to_u8(x: f64) -> u8 {
    let x = x.min(255.0);
    let t = x as u32;
    (t + u32::from(x - t as f64 >= 0.5)).min(255) as u8
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lidar {
    pub pos: [f64; 3],
    pub channels: u32,
    pub upper_fov_deg: f64,
    pub lower_fov_deg: f64,
    pub range: f64,
    /// Horizontal samples per channel over a full 360° turn.
    pub azimuth_steps: u32,
    /// Std of Gaussian range noise (m).
    pub range_noise: f64,
    /// CARLA's intensity model: exp(−attenuation · distance).
    pub attenuation: f64,
}

impl Default for Lidar {
    fn default() -> Self {
        // 600k points/s at 10 Hz = 60k per turn = 64 × 937.5; one 20 Hz tick is half a turn (~30k points).
        Self { pos: [0.0, 0.0, 2.5], channels: 64, upper_fov_deg: 10.0, lower_fov_deg: -30.0, range: 85.0, azimuth_steps: 938, range_noise: 0.0, attenuation: 0.004 }
    }
}

impl Lidar {
    /// Elevation of channel `c` (degrees), evenly spaced from the upper to the lower limit.
    pub fn elevation_deg(&self, c: u32) -> f64 {
        self.upper_fov_deg + (self.lower_fov_deg - self.upper_fov_deg) * c as f64 / (self.channels - 1) as f64
    }

    /// Cast the azimuth range [az0, az1) (radians, 0 = forward, CCW) and return points in the sensor frame
    /// (REP-103 axes at the mount): x, y, z, intensity.
    pub fn scan(&self, scene: &Scene, ego: &EgoPose, az0: f64, az1: f64, rng: &mut impl Rng) -> Vec<[f32; 4]> {
        let origin = ego.to_world(self.pos);
        let step = std::f64::consts::TAU / self.azimuth_steps as f64;
        let n_az = ((az1 - az0) / step).round().max(0.0) as u32;
        let noise = Normal::new(0.0, self.range_noise.max(1e-12)).unwrap();
        let mut pts = Vec::with_capacity((n_az * self.channels) as usize);
        let elevations: Vec<(f64, f64)> = (0..self.channels).map(|c| self.elevation_deg(c).to_radians().sin_cos()).collect();
        let (sy, cy) = ego.yaw.sin_cos();
        for a in 0..n_az {
            let az = az0 + a as f64 * step;
            let (sa, ca) = az.sin_cos();
            // World azimuth = ego yaw + az, without a sincos per ray.
            let (swa, cwa) = (sy * ca + cy * sa, cy * ca - sy * sa);
            for &(se, ce) in &elevations {
                let d_local = [ce * ca, ce * sa, se];
                let dir = Vector3::new(ce * cwa, ce * swa, se);
                if let Some(hit) = scene.raycast(&origin, &dir, self.range) {
                    let r = if self.range_noise > 0.0 { hit.t + noise.sample(rng) } else { hit.t };
                    let i = (-self.attenuation * hit.t).exp();
                    pts.push([(r * d_local[0]) as f32, (r * d_local[1]) as f32, (r * d_local[2]) as f32, i as f32]);
                }
            }
        }
        pts
    }
}

/// The TF++ BEV histogram of a sweep from [`Lidar::scan`], through the same preprocessing as real PointCloud2s.
pub fn bev_of_sweep(pts: &[[f32; 4]]) -> Vec<f32> {
    let data = crate::preprocess::lidar::pack_xyzi(pts);
    let fields = crate::preprocess::lidar::xyzi_fields();
    let view = crate::preprocess::CloudView::unorganized(&fields, 16, &data);
    let mut pre = crate::preprocess::LidarPreprocessor::new(crate::preprocess::LidarConfig::default());
    pre.process(&view, None).expect("a ray-cast sweep is well formed").0.to_vec()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::geometry::{Box3, Class};
    use rand::SeedableRng;

    fn scene_with(b: Box3) -> Scene {
        let mut s = Scene::new(Box::new(|_, _| [80, 80, 80]));
        s.boxes.push(b);
        s
    }

    #[test]
    fn round_to_u8_is_round_then_clamp() {
        let xs = [0.0, 0.49999999999999994, 0.5, 1.5, 2.5, 126.49999999999999, 126.5, 254.5, 254.99, 255.0, 255.4, 300.0, 1e12];
        for x in xs.into_iter().chain((0..100_000).map(|i| i as f64 * 0.002_7)) {
            assert_eq!(round_to_u8(x), x.round().clamp(0.0, 255.0) as u8, "{x}");
        }
    }

    #[test]
    fn a_box_appears_at_the_predicted_pixel() {
        // A red box 20 m ahead, 3 m to the LEFT, 1.6 m tall; ego at a non-trivial world pose.
        let ego = EgoPose { x: 100.0, y: -40.0, yaw: 0.6 };
        let c_ego = [20.0, 3.0, 0.8];
        let w = ego.to_world(c_ego);
        let b = Box3 { center: [w.x, w.y, w.z], half: [0.4, 0.4, 0.8], yaw: 0.6, color: [255, 0, 0], class: Class::Vehicle };
        let cam = Camera::default();
        let img = cam.render(&scene_with(b), &ego);
        let (mut su, mut sv, mut n) = (0.0, 0.0, 0.0);
        for v in 0..256usize {
            for u in 0..1024usize {
                let p = &img[(v * 1024 + u) * 3..][..3];
                if p[0] > 100 && p[1] < 30 && p[2] < 30 {
                    su += u as f64 + 0.5;
                    sv += v as f64 + 0.5;
                    n += 1.0;
                }
            }
        }
        assert!(n > 20.0, "box visible ({n} px)");
        // By hand: f = 512 / tan(55°) = 358.50; the front face centre is at x = 20 − 0.4 + 1.5 = 21.1 from the
        // camera, y = 3, z = 0.8 − 2.0 → u = 512 − 358.50·3/21.1 = 461.03, v = 128 + 358.50·1.2/21.1 = 148.39.
        let f = 512.0 / 55f64.to_radians().tan();
        assert!((f - 358.50).abs() < 0.01);
        let (u, v) = (512.0 - f * 3.0 / 21.1, 128.0 + f * 1.2 / 21.1);
        assert!((su / n - u).abs() < 1.0 && (sv / n - v).abs() < 1.0, "centroid ({}, {}) vs ({u}, {v})", su / n, sv / n);
        assert_eq!(cam.project([19.6, 3.0, 0.8]).map(|(a, b)| (a.round(), b.round())), Some((u.round(), v.round())));
    }

    #[test]
    fn the_same_box_lands_in_the_predicted_bev_cells() {
        // Box 12 m ahead, 5 m LEFT (REP-103), so CARLA y = −5: rows around (32 − 5)·4 = 108; its rear face at
        // x = 12 − 1 = 11 m → column (32 + 11)·4 = 172.
        let ego = EgoPose { x: -30.0, y: 7.0, yaw: -1.1 };
        let w = ego.to_world([12.0, 5.0, 0.8]);
        let b = Box3 { center: [w.x, w.y, w.z], half: [1.0, 0.9, 0.8], yaw: -1.1, color: [200, 30, 30], class: Class::Vehicle };
        let lidar = Lidar::default();
        let pts = lidar.scan(&scene_with(b), &ego, 0.0, std::f64::consts::TAU, &mut rand_chacha::ChaCha8Rng::seed_from_u64(0));
        let bev = bev_of_sweep(&pts);
        let cells: Vec<(usize, usize)> = bev.iter().enumerate().filter(|(_, v)| **v > 0.0).map(|(i, _)| (i / 256, i % 256)).collect();
        assert!(!cells.is_empty(), "the ground is filtered out, the box is not");
        for (r, c) in &cells {
            // Occupied cells are within the box footprint: y_carla ∈ [−5.9, −4.1] → rows 104..=111; x ∈ [11, 13] → cols 172..=179.
            assert!((104..=111).contains(r) && (172..=179).contains(c), "cell ({r}, {c}) outside the box footprint");
        }
        assert!(cells.iter().any(|&(_, c)| c == 172), "the rear face at x = 11 m is seen");
    }

    #[test]
    fn lidar_ranges_to_a_wall_match_ground_truth_within_noise() {
        // A wall across the road, its near face exactly 30 m ahead of the sensor.
        let ego = EgoPose::default();
        let wall = Box3 { center: [30.5, 0.0, 5.0], half: [0.5, 30.0, 5.0], yaw: 0.0, color: [150, 150, 150], class: Class::Building };
        let lidar = Lidar { range_noise: 0.02, ..Default::default() };
        let half = 20f64.to_radians();
        let pts = lidar.scan(&scene_with(wall), &ego, -half, half, &mut rand_chacha::ChaCha8Rng::seed_from_u64(1));
        // Wall returns: far ahead and above the ground (ground hits lie at z = −2.5 in the sensor frame).
        let on_wall: Vec<&[f32; 4]> = pts.iter().filter(|p| p[0] > 25.0 && p[2] > -2.45).collect();
        assert!(on_wall.len() > 500);
        let mut worst: f64 = 0.0;
        let mut sum = 0.0;
        for p in &on_wall {
            // Ground truth along this ray: r = 30 / cos(angle to the wall normal) = 30·|p| / x.
            let r = ((p[0] as f64).powi(2) + (p[1] as f64).powi(2) + (p[2] as f64).powi(2)).sqrt();
            let truth = 30.0 * r / p[0] as f64;
            let e = r - truth;
            worst = worst.max(e.abs());
            sum += e;
        }
        assert!(worst < 5.0 * 0.02 + 0.002, "worst range error {worst} with σ = 0.02");
        assert!((sum / on_wall.len() as f64).abs() < 0.01, "unbiased");
        // Intensity follows CARLA's exp(−0.004 d).
        let p = on_wall[0];
        assert!((p[3] as f64 - (-0.004f64 * 30.0 / (p[0] as f64 / (p[0] as f64).hypot(p[1] as f64).hypot(p[2] as f64))).exp()).abs() < 1e-3);
        // 64 channels, +10° … −30°.
        assert_eq!(lidar.elevation_deg(0), 10.0);
        assert_eq!(lidar.elevation_deg(63), -30.0);
    }
}
