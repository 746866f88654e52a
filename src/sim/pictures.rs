//! PNG pictures of the world: a town with its routes, and a rendered sensor sample (camera + LiDAR BEV).
use super::geometry::{Box3, Class, EgoPose};
use super::sensors::{bev_of_sweep, Camera, Lidar};
use super::town::Town;
use rand::SeedableRng;

fn in_box(b: &Box3, x: f64, y: f64) -> bool {
    let (s, c) = b.yaw.sin_cos();
    let (dx, dy) = (x - b.center[0], y - b.center[1]);
    (c * dx + s * dy).abs() <= b.half[0] && (-s * dx + c * dy).abs() <= b.half[1]
}

/// Top view of the town at `m_per_px`, with each route's lane line and its target points.
pub fn town_map(town: &Town, routes: &[Vec<[f64; 2]>], m_per_px: f64) -> image::RgbImage {
    town_map_with_transform(town, routes, m_per_px).0
}

/// [`town_map`] and its pixel transform: world (x, y) → pixel ((x − x0) / m_per_px, (y1 − y) / m_per_px).
pub fn town_map_with_transform(town: &Town, routes: &[Vec<[f64; 2]>], m_per_px: f64) -> (image::RgbImage, serde_json::Value) {
    let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
    for n in &town.nodes {
        x0 = x0.min(n[0] - 40.0);
        y0 = y0.min(n[1] - 40.0);
        x1 = x1.max(n[0] + 40.0);
        y1 = y1.max(n[1] + 40.0);
    }
    let (w, h) = (((x1 - x0) / m_per_px) as u32, ((y1 - y0) / m_per_px) as u32);
    let paint = town.ground_paint();
    let mut img = image::RgbImage::new(w, h);
    for py in 0..h {
        for px in 0..w {
            // North up: image row 0 is the largest y.
            let (x, y) = (x0 + (px as f64 + 0.5) * m_per_px, y1 - (py as f64 + 0.5) * m_per_px);
            let mut c = paint(x, y);
            if let Some(b) = town.boxes.iter().find(|b| in_box(b, x, y)) {
                c = match b.class {
                    Class::Building => [110, 100, 95],
                    _ => b.color,
                };
            }
            img.put_pixel(px, py, image::Rgb(c));
        }
    }
    let palette = [[255, 200, 0], [0, 200, 255], [255, 0, 200], [0, 255, 120], [255, 120, 0], [150, 120, 255]];
    let dot = |x: f64, y: f64, r: i64, c: [u8; 3], img: &mut image::RgbImage| {
        let (cx, cy) = (((x - x0) / m_per_px) as i64, ((y1 - y) / m_per_px) as i64);
        for dy in -r..=r {
            for dx in -r..=r {
                let (qx, qy) = (cx + dx, cy + dy);
                if dx * dx + dy * dy <= r * r && qx >= 0 && qy >= 0 && (qx as u32) < w && (qy as u32) < h {
                    img.put_pixel(qx as u32, qy as u32, image::Rgb(c));
                }
            }
        }
    };
    for (i, r) in routes.iter().enumerate() {
        let c = palette[i % palette.len()];
        for p in r {
            dot(p[0], p[1], 1, c, &mut img);
        }
        for p in Town::target_points(r, super::episode::TARGET_SPACING_M) {
            dot(p[0], p[1], 3, c, &mut img);
        }
    }
    for (_, p, _) in &town.lights {
        dot(p[0], p[1], 2, [255, 40, 40], &mut img);
    }
    for (_, p, _) in &town.stop_signs {
        dot(p[0], p[1], 2, [255, 255, 255], &mut img);
    }
    (img, serde_json::json!({"x0": x0, "y1": y1, "m_per_px": m_per_px, "width": w, "height": h}))
}

/// The camera image (1024×256) above the LiDAR BEV the model sees (256×256, shown 2×; forward is to the right,
/// the ego's left at the top, as in TF++) for the ego at `pose`.
pub fn sensor_sample(town: &Town, pose: &EgoPose) -> image::RgbImage {
    let scene = town.scene();
    let cam = Camera::default();
    let rgb = cam.render(&scene, pose);
    let lidar = Lidar::default();
    let pts = lidar.scan(&scene, pose, 0.0, std::f64::consts::TAU, &mut rand_chacha::ChaCha8Rng::seed_from_u64(0));
    let bev = bev_of_sweep(&pts);
    let mut img = image::RgbImage::from_pixel(1024, 256 + 512, image::Rgb([20, 20, 20]));
    for v in 0..256u32 {
        for u in 0..1024u32 {
            let p = &rgb[((v * 1024 + u) * 3) as usize..][..3];
            img.put_pixel(u, v, image::Rgb([p[0], p[1], p[2]]));
        }
    }
    for r in 0..512u32 {
        for c in 0..512u32 {
            let val = bev[((r / 2) * 256 + c / 2) as usize];
            let g = (40.0 + 215.0 * val) as u8;
            let px = if val > 0.0 { [g, g, 60] } else { [35, 35, 45] };
            img.put_pixel(256 + c, 256 + r, image::Rgb(px));
        }
    }
    // The ego in the BEV: the grid centre.
    for d in 0..6u32 {
        img.put_pixel(256 + 256 - 3 + d, 256 + 256, image::Rgb([255, 60, 60]));
        img.put_pixel(256 + 256, 256 + 256 - 3 + d, image::Rgb([255, 60, 60]));
    }
    img
}
