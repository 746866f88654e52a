//! `endfuser scene`: the generated static test scene (camera PNG + KITTI `.bin` point cloud).
use anyhow::{Context, Result};
use endfuser::preprocess::lidar::pack_xyzi;
use endfuser::scene;
use std::path::Path;

pub fn run(dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir)?;
    let bgra = scene::camera_bgra();
    let rgb: Vec<u8> = bgra.chunks_exact(4).flat_map(|p| [p[2], p[1], p[0]]).collect();
    image::RgbImage::from_raw(scene::WIDTH, scene::HEIGHT, rgb).context("scene image")?.save(dir.join("camera.png"))?;
    std::fs::write(dir.join("lidar.bin"), pack_xyzi(&scene::lidar_xyzi(30_000 - scene::OBJECT_POINTS)))?;
    println!("wrote {}/camera.png and {}/lidar.bin (KITTI x,y,z,intensity; LiDAR frame, sensor 2.5 m up)", dir.display(), dir.display());
    Ok(())
}
