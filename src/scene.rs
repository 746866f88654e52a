//! A static, generated test scene (a straight road, a car ahead on the left, a row of poles on the right) for the
//! demo and the benchmarks. It is deliberately asymmetric so that a frame mix-up shows. It is not the driving
//! simulator: it has no dynamics and no traffic, only one camera image and one LiDAR sweep.

pub const WIDTH: u32 = 1024;
pub const HEIGHT: u32 = 256;

/// The car's centre in REP-103 `base_link` (12 m ahead, 2.5 m left), half extents (m).
pub const CAR_CENTER: [f32; 3] = [12.0, 2.5, 0.8];
pub const CAR_HALF: [f32; 3] = [2.2, 0.9, 0.8];

/// bgra8 camera image, as carla-ros-bridge publishes it: sky, grey road with a dashed centre line, and the car as a
/// red block left of centre.
pub fn camera_bgra() -> Vec<u8> {
    let (w, h) = (WIDTH as usize, HEIGHT as usize);
    let mut img = vec![0u8; w * h * 4];
    let horizon = h / 2;
    for y in 0..h {
        for x in 0..w {
            let px = &mut img[(y * w + x) * 4..][..4];
            let (r, g, b) = if y < horizon {
                (110 + (y * 80 / horizon) as u8, 160 + (y * 60 / horizon) as u8, 230)
            } else {
                // Road trapezoid widening towards the bottom.
                let t = (y - horizon) as f32 / (h - horizon) as f32;
                let half = 20.0 + t * 480.0;
                let dx = x as f32 - w as f32 / 2.0;
                if dx.abs() < half {
                    let dash = ((t * 12.0) as i32) % 2 == 0;
                    if dx.abs() < 2.0 + 4.0 * t && dash {
                        (235, 235, 235)
                    } else {
                        (90, 90, 95)
                    }
                } else {
                    (70, 120, 60)
                }
            };
            px.copy_from_slice(&[b, g, r, 255]);
        }
    }
    // The car: left of centre, just below the horizon.
    for y in horizon - 14..horizon + 10 {
        for x in w / 2 - 230..w / 2 - 120 {
            img[(y * w + x) * 4..][..4].copy_from_slice(&[30, 30, 200, 255]);
        }
    }
    img
}

/// Points on the car and the poles (the rest of a sweep is ground).
pub const OBJECT_POINTS: usize = 40 * 20 * 2 + 6 * 30;

/// One LiDAR sweep in the sensor frame (REP-103 axes, sensor 2.5 m above base_link): x, y, z, intensity float32.
pub fn lidar_xyzi(n_ground: usize) -> Vec<[f32; 4]> {
    let z0 = -2.5; // ground, seen from the sensor
    let mut pts = Vec::with_capacity(n_ground + OBJECT_POINTS);
    // Ground rings out to 40 m (all below the 0.2 m split: they must not appear in the BEV).
    let rings = 32;
    for i in 0..n_ground {
        let rad = 3.0 + 37.0 * (i % rings) as f32 / rings as f32;
        let a = i as f32 * 2.399_963; // golden angle: an even spread for any count
        pts.push([rad * a.cos(), rad * a.sin(), z0, 0.3]);
    }
    // The car's surfaces facing the sensor (rear and right side).
    let [cx, cy, cz] = CAR_CENTER;
    let [hx, hy, hz] = CAR_HALF;
    for i in 0..40 {
        for j in 0..20 {
            let u = i as f32 / 39.0;
            let v = j as f32 / 19.0;
            pts.push([cx - hx, cy - hy + 2.0 * hy * u, z0 + cz - hz + 2.0 * hz * v, 0.8]);
            pts.push([cx - hx + 2.0 * hx * u, cy - hy, z0 + cz - hz + 2.0 * hz * v, 0.8]);
        }
    }
    // Poles every 8 m on the right (y = −4 m), 3 m tall.
    for p in 0..6 {
        let x = 4.0 + 8.0 * p as f32;
        for k in 0..30 {
            pts.push([x, -4.0, z0 + 0.05 + 0.1 * k as f32, 0.5]);
        }
    }
    pts
}

