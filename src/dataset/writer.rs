//! Writing the TF++ layout's files: gzipped JSON (`measurements/`, `boxes/`, `results.json.gz`), LAZ point clouds
//! (`lidar/`), JPEG camera images and PNG BEV labels. Callers hand over values already in the CARLA convention.
use anyhow::{Context, Result};
use std::io::Write;
use std::path::Path;

/// `measurements/%04d.json.gz`, `boxes/%04d.json.gz`, `results.json.gz`.
pub fn write_gz(path: &Path, v: &serde_json::Value) -> Result<()> {
    let f = std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    let mut gz = flate2::write::GzEncoder::new(f, flate2::Compression::fast());
    gz.write_all(serde_json::to_string(v)?.as_bytes())?;
    gz.finish()?;
    Ok(())
}

/// `lidar/%04d.laz`: points in the CARLA ego frame, millimetre resolution (point format 0).
pub fn write_laz(path: &Path, pts: &[[f64; 3]]) -> Result<()> {
    let mut b = las::Builder::default();
    b.point_format = las::point::Format::new(0)?;
    let min = |k: usize| pts.iter().map(|p| p[k]).fold(f64::INFINITY, f64::min);
    let off = [min(0), min(1), min(2)].map(|m| if m.is_finite() { m } else { 0.0 });
    b.transforms = las::Vector {
        x: las::Transform { scale: 0.001, offset: off[0] },
        y: las::Transform { scale: 0.001, offset: off[1] },
        z: las::Transform { scale: 0.001, offset: off[2] },
    };
    let mut w = las::Writer::from_path(path, b.into_header()?).with_context(|| format!("creating {}", path.display()))?;
    for p in pts {
        w.write_point(las::Point { x: p[0], y: p[1], z: p[2], ..Default::default() })?;
    }
    w.close()?;
    Ok(())
}

/// `rgb/%04d.jpg` (and `rgb_augmented/`): an RGB buffer of `width` × `height`.
pub fn write_jpg(path: &Path, rgb: Vec<u8>, width: u32, height: u32) -> Result<()> {
    image::RgbImage::from_raw(width, height, rgb).context("camera buffer")?.save_with_format(path, image::ImageFormat::Jpeg).with_context(|| format!("writing {}", path.display()))
}

/// `bev_semantics/%04d.png` (and `bev_semantics_augmented/`): [`super::BEV_SIDE`]² class ids.
pub fn write_bev_png(path: &Path, classes: Vec<u8>) -> Result<()> {
    let side = super::BEV_SIDE as u32;
    image::GrayImage::from_raw(side, side, classes).context("BEV buffer")?.save_with_format(path, image::ImageFormat::Png).with_context(|| format!("writing {}", path.display()))
}
