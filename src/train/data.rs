//! TF++-layout datasets (ours from `sim collect`, or the public TF++ data): route discovery, frame loading, TF++'s
//! future-waypoint labels, and a preprocessed in-memory cache built with the inference preprocessing
//! ([`ImagePreprocessor`], [`LidarPreprocessor`]) so that training sees exactly what the node sees.
use crate::preprocess::{CloudView, Encoding, ImagePreprocessor, ImageView, LidarConfig, LidarPreprocessor};
use anyhow::{bail, Context, Result};
use std::io::Read;
use std::path::{Path, PathBuf};
use tch::{Kind, Tensor};

/// TF++'s loader skips the first `skip_first` = 10 saved frames and needs 8 future frames for the labels.
pub const SKIP_FIRST: usize = 10;
pub const PRED_LEN: usize = 8;

fn read_gz_json(path: &Path) -> Result<serde_json::Value> {
    let f = std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let mut s = String::new();
    flate2::read::GzDecoder::new(f).read_to_string(&mut s).with_context(|| format!("decompressing {}", path.display()))?;
    serde_json::from_str(&s).with_context(|| format!("parsing {}", path.display()))
}

/// A route folder (`rgb/`, `lidar/`, `measurements/`, `results.json.gz`).
#[derive(Debug, Clone)]
pub struct Route {
    pub dir: PathBuf,
    pub frames: usize,
    /// Keep every `stride`-th sample of the route (1 = all): consecutive frames are near copies, and the training
    /// cache must fit in memory. Labels still come from every saved frame.
    pub stride: usize,
}

/// Every route folder under `roots` that TF++ would train on: `results.json.gz` present with
/// `scores.score_composed` == 100 (unless `all` is set), or labelled by expert rollouts whatever its score; sorted
/// by path.
pub fn find_routes(roots: &[PathBuf], all: bool) -> Result<Vec<Route>> {
    let mut out = vec![];
    let mut stack: Vec<PathBuf> = roots.to_vec();
    while let Some(d) = stack.pop() {
        if d.join("measurements").is_dir() {
            let res = d.join("results.json.gz");
            let results = if res.exists() { Some(read_gz_json(&res)?) } else { None };
            let perfect = results.as_ref().is_some_and(|r| r["scores"]["score_composed"].as_f64().is_some_and(|s| s >= 100.0 - 1e-9));
            // DAgger routes: the score is the driver's, every label the expert's (`sim collect --policy model`).
            let expert_labelled = results.as_ref().is_some_and(|r| r["meta"]["labels"] == crate::sim::dataset::ROLLOUT_LABELS);
            if perfect || expert_labelled || all {
                let frames = std::fs::read_dir(d.join("measurements"))?.filter(|e| e.as_ref().is_ok_and(|e| e.file_name().to_string_lossy().ends_with(".json.gz"))).count();
                out.push(Route { dir: d, frames, stride: 1 });
            }
            continue;
        }
        if d.is_dir() {
            for e in std::fs::read_dir(&d).with_context(|| format!("listing {}", d.display()))? {
                stack.push(e?.path());
            }
        }
    }
    out.sort_by(|a, b| a.dir.cmp(&b.dir));
    Ok(out)
}

/// One training sample's raw inputs and label, CARLA ego frame (x forward, y right), metres.
#[derive(Debug, Clone)]
pub struct RawSample {
    pub rgb: image::RgbImage,
    /// LiDAR points (ego frame, z up from the ground).
    pub points: Vec<[f32; 3]>,
    pub target_point: [f32; 2],
    pub speed: f32,
    pub waypoints: [[f32; 2]; PRED_LEN],
    /// TF++ BEV semantic label (`bev_semantics/%04d.png`, 256 × 256 class ids, LiDAR-histogram orientation), when the
    /// dataset has it.
    pub bev_semantics: Option<Vec<u8>>,
    /// The expert's hazard flags and junction flag at this frame (for oversampling and per-situation scores).
    pub situation: Situation,
}

use crate::sim::bev::SIDE as BEV_SIDE;

/// Read a BEV semantic label PNG if it exists: `None` when the file is absent, an error naming it when it is not
/// a 256 × 256 grey image of class ids < 11.
fn read_bev_semantics(path: &Path) -> Result<Option<Vec<u8>>> {
    if !path.exists() {
        return Ok(None);
    }
    let img = image::open(path).with_context(|| format!("reading {}", path.display()))?.to_luma8();
    if img.width() as usize != BEV_SIDE || img.height() as usize != BEV_SIDE {
        bail!("{}: BEV semantics must be {BEV_SIDE} x {BEV_SIDE}, is {} x {}", path.display(), img.width(), img.height());
    }
    let v = img.into_raw();
    if let Some(c) = v.iter().find(|&&c| c as usize >= crate::sim::bev::CLASSES) {
        bail!("{}: class id {c} out of range (TF++ has {} BEV classes)", path.display(), crate::sim::bev::CLASSES);
    }
    Ok(Some(v))
}

fn ego_matrix(m: &serde_json::Value, path: &Path) -> Result<nalgebra::Matrix4<f64>> {
    let rows = m["ego_matrix"].as_array().with_context(|| format!("{}: no ego_matrix", path.display()))?;
    let mut out = nalgebra::Matrix4::zeros();
    for (r, row) in rows.iter().enumerate().take(4) {
        for (c, v) in row.as_array().into_iter().flatten().enumerate().take(4) {
            out[(r, c)] = v.as_f64().unwrap_or(f64::NAN);
        }
    }
    Ok(out)
}

fn read_laz(path: &Path) -> Result<Vec<[f32; 3]>> {
    use las::Reader;
    let mut r = Reader::from_path(path).with_context(|| format!("opening {}", path.display()))?;
    r.points().map(|p| p.map(|p| [p.x as f32, p.y as f32, p.z as f32]).with_context(|| format!("reading {}", path.display()))).collect()
}

/// Frame `i`'s waypoint label: the expert's rollout (`expert_waypoints`, DAgger data) when the frame has one,
/// else TF++'s driven future ([`waypoint_labels`]).
pub fn frame_labels(measurements: &[serde_json::Value], i: usize, dir: &Path) -> Result<[[f32; 2]; PRED_LEN]> {
    let Some(wps) = measurements[i].get("expert_waypoints") else { return waypoint_labels(measurements, i, dir) };
    let bad = || format!("{}: frame {i}'s expert_waypoints is not {PRED_LEN} [x, y] pairs", dir.display());
    let rows = wps.as_array().filter(|r| r.len() == PRED_LEN).with_context(bad)?;
    let mut out = [[0f32; 2]; PRED_LEN];
    for (w, row) in out.iter_mut().zip(rows) {
        let xy = row.as_array().filter(|a| a.len() == 2).with_context(bad)?;
        *w = [xy[0].as_f64().with_context(bad)? as f32, xy[1].as_f64().with_context(bad)? as f32];
    }
    Ok(out)
}

/// TF++ `get_waypoints`: wp_k = R0ᵀ (t_k − t0) for the 8 frames after `i`, from the ego matrices.
pub fn waypoint_labels(measurements: &[serde_json::Value], i: usize, dir: &Path) -> Result<[[f32; 2]; PRED_LEN]> {
    let m0 = ego_matrix(&measurements[i], dir)?;
    let inv = m0.try_inverse().with_context(|| format!("{}: singular ego_matrix at frame {i}", dir.display()))?;
    let mut out = [[0f32; 2]; PRED_LEN];
    for (k, w) in out.iter_mut().enumerate() {
        let mk = ego_matrix(&measurements[i + 1 + k], dir)?;
        let p = inv * mk * nalgebra::Vector4::new(0.0, 0.0, 0.0, 1.0);
        *w = [p[0] as f32, p[1] as f32];
    }
    Ok(out)
}

/// Candidate sample indices of a route: [SKIP_FIRST, N − PRED_LEN − 1).
pub fn sample_range(frames: usize) -> std::ops::Range<usize> {
    SKIP_FIRST..frames.saturating_sub(PRED_LEN + 1).max(SKIP_FIRST)
}

/// The samples trained on: `sample_range`, less those whose label window (the intervals after frames
/// i..i+PRED_LEN) holds a disturbed control (`expert_perturbed`, recovery data), so every label is the expert's own
/// driving. Datasets without the field (TF++'s, plain collections) keep every sample. A frame with its own expert
/// rollout label (DAgger) is kept when that rollout was clean (`expert_waypoints` not null), whoever drove after it.
pub fn sample_indices(ms: &[serde_json::Value]) -> Vec<usize> {
    let disturbed = |k: usize| ms[k]["expert_perturbed"].as_bool().unwrap_or(false);
    sample_range(ms.len())
        .filter(|&i| match ms[i].get("expert_waypoints") {
            Some(w) => !w.is_null(),
            None => !(i..i + PRED_LEN).any(disturbed),
        })
        .collect()
}

/// [`sample_indices`], every `route.stride`-th of them.
fn route_sample_indices(route: &Route, ms: &[serde_json::Value]) -> Vec<usize> {
    sample_indices(ms).into_iter().step_by(route.stride.max(1)).collect()
}

/// TF++'s camera-shift label transform (`tfpp.md` §7), CARLA ego frame: p' = R(rot)ᵀ · (p − [0, shift]), i.e. a
/// point seen from the virtual ego moved `shift_m` right and turned `rot_deg` clockwise.
pub fn into_shifted_frame(p: [f32; 2], shift_m: f32, rot_deg: f32) -> [f32; 2] {
    let (s, c) = rot_deg.to_radians().sin_cos();
    let (qx, qy) = (p[0], p[1] - shift_m);
    [c * qx + s * qy, -s * qx + c * qy]
}

impl RawSample {
    /// The same frame through the augmented camera: its image (and BEV label, rendered from the shifted camera),
    /// and every geometric input and label moved into the shifted frame (the LiDAR before binning, as TF++ does).
    pub fn shifted(&self, rgb: image::RgbImage, bev_semantics: Option<Vec<u8>>, shift_m: f32, rot_deg: f32) -> Self {
        let mv = |p: [f32; 2]| into_shifted_frame(p, shift_m, rot_deg);
        Self {
            rgb,
            points: self.points.iter().map(|p| { let q = mv([p[0], p[1]]); [q[0], q[1], p[2]] }).collect(),
            target_point: mv(self.target_point),
            speed: self.speed,
            waypoints: self.waypoints.map(mv),
            bev_semantics,
            situation: self.situation,
        }
    }
}

/// Load one route's samples, each with its camera-shift twin when `augmented` (which then needs `rgb_augmented/`).
pub fn load_route_with(route: &Route, augmented: bool) -> Result<Vec<(RawSample, Option<RawSample>)>> {
    let dir = &route.dir;
    let ms = read_measurements(route)?;
    let plain = samples_of(route, &ms)?;
    if !augmented {
        return Ok(plain.into_iter().map(|s| (s, None)).collect());
    }
    route_sample_indices(route, &ms)
        .into_iter()
        .zip(plain)
        .map(|(i, s)| {
            let m = &ms[i];
            let num = |k: &str| m[k].as_f64().with_context(|| format!("{}: frame {i} has no {k} (collected with --no-shift-camera?)", dir.display()));
            let (t, r) = (num("augmentation_translation")? as f32, num("augmentation_rotation")? as f32);
            let path = dir.join(format!("rgb_augmented/{i:04}.jpg"));
            let rgb = image::open(&path).with_context(|| format!("reading {} (camera-shift augmentation needs it; collect without --no-shift-camera)", path.display()))?.to_rgb8();
            let bev = if s.bev_semantics.is_some() {
                let p = dir.join(format!("bev_semantics_augmented/{i:04}.png"));
                Some(read_bev_semantics(&p)?.with_context(|| format!("{} missing (the plain frame has its BEV label)", p.display()))?)
            } else {
                None
            };
            let aug = s.shifted(rgb, bev, t, r);
            Ok((s, Some(aug)))
        })
        .collect()
}

/// Load one route's samples.
pub fn load_route(route: &Route) -> Result<Vec<RawSample>> {
    samples_of(route, &read_measurements(route)?)
}

/// Every frame's `measurements/*.json.gz` of a route (the labels need the frames after each sample too).
pub fn read_measurements(route: &Route) -> Result<Vec<serde_json::Value>> {
    (0..route.frames).map(|i| read_gz_json(&route.dir.join(format!("measurements/{i:04}.json.gz")))).collect()
}

/// A frame's situation from the expert's measurements: the first hazard flag set (a red light, a leading vehicle, a
/// stop sign, a walker), and whether the ego is in a junction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Situation {
    pub hazard: Option<&'static str>,
    pub junction: bool,
}

impl Situation {
    pub const HAZARDS: [&'static str; 4] = ["light_hazard", "vehicle_hazard", "stop_sign_hazard", "walker_hazard"];

    pub fn of(m: &serde_json::Value) -> Self {
        let on = |k: &str| m[k].as_bool().unwrap_or(false);
        Self { hazard: Self::HAZARDS.into_iter().find(|k| on(k)), junction: on("junction") }
    }
}

/// The usable samples of a route, given its measurements.
fn samples_of(route: &Route, ms: &[serde_json::Value]) -> Result<Vec<RawSample>> {
    let dir = &route.dir;
    route_sample_indices(route, ms)
        .into_iter()
        .map(|i| {
            let m = &ms[i];
            let f2 = |k: &str| -> Result<[f32; 2]> {
                let a = m[k].as_array().with_context(|| format!("{}: frame {i} has no {k}", dir.display()))?;
                Ok([a[0].as_f64().unwrap_or(f64::NAN) as f32, a[1].as_f64().unwrap_or(f64::NAN) as f32])
            };
            let rgb_path = dir.join(format!("rgb/{i:04}.jpg"));
            let rgb = image::open(&rgb_path).with_context(|| format!("reading {}", rgb_path.display()))?.to_rgb8();
            Ok(RawSample {
                rgb,
                points: read_laz(&dir.join(format!("lidar/{i:04}.laz")))?,
                target_point: f2("target_point")?,
                speed: m["speed"].as_f64().with_context(|| format!("{}: frame {i} has no speed", dir.display()))? as f32,
                waypoints: frame_labels(ms, i, dir)?,
                bev_semantics: read_bev_semantics(&dir.join(format!("bev_semantics/{i:04}.png")))?,
                situation: Situation::of(m),
            })
        })
        .collect()
}

/// Preprocessed samples, stored compactly: the model-size image as u8 (the bilinear-aa resize rounded, at most
/// half a grey level from the float the node computes), the BEV as hit counts (the histogram is count / 5, so the
/// u8 counts are exact).
pub struct Cache {
    pub images: Tensor,
    pub bevs: Tensor,
    /// (N, 2) CARLA ego, m; (N, 1) m/s; (N, 8, 2) CARLA ego, m.
    pub target_points: Tensor,
    pub speeds: Tensor,
    pub waypoints: Tensor,
    /// (N, 256, 256) u8 BEV semantic class ids, when every frame (and twin) has its label.
    pub bev_labels: Option<Tensor>,
    /// Each frame's [`Situation`] (`frames` of them: a twin's is its frame's).
    pub situations: Vec<Situation>,
    /// Frames; with camera-shift twins the tensors hold 2 × `frames` rows and row `i + frames` is frame `i`'s twin.
    pub frames: i64,
    pub has_shifted: bool,
}

/// Runs the inference preprocessing on raw samples.
pub struct Preprocessor {
    image: ImagePreprocessor,
    lidar: LidarPreprocessor,
    image_hw: [i64; 2],
    max_hits: f32,
    fields: Vec<crate::preprocess::PointField>,
    packed: Vec<u8>,
}

impl Preprocessor {
    pub fn new(image_hw: [i64; 2]) -> Self {
        let lidar = LidarConfig::default();
        let max_hits = lidar.bev.hist_max_per_pixel;
        Self { image: ImagePreprocessor::default(), lidar: LidarPreprocessor::new(lidar), image_hw, max_hits, fields: crate::scene::xyzi_fields(), packed: vec![] }
    }

    /// (image u8 (3, H, W), BEV counts u8 (1, 256, 256)).
    pub fn process(&mut self, s: &RawSample) -> Result<(Tensor, Tensor)> {
        let view = ImageView { width: s.rgb.width(), height: s.rgb.height(), step: s.rgb.width() * 3, encoding: Encoding::Rgb8, data: s.rgb.as_raw() };
        let img = self.image.to_tensor(&view, self.image_hw).map_err(|e| anyhow::anyhow!("image: {e}"))?;
        let img = img.round().clamp(0.0, 255.0).to_kind(Kind::Uint8).squeeze_dim(0);
        // The ego-frame (CARLA) points back into the LiDAR's own REP-103 frame, as a PointCloud2 would carry them.
        let mount = self.lidar.config().extrinsics.translation;
        self.packed.clear();
        for p in &s.points {
            for v in [p[0] - mount[0] as f32, -p[1] - mount[1] as f32, p[2] - mount[2] as f32, 0.0] {
                self.packed.extend_from_slice(&v.to_le_bytes());
            }
        }
        let n = s.points.len() as u32;
        let cloud = CloudView { width: n, height: 1, point_step: 16, row_step: 16 * n, fields: &self.fields, is_bigendian: false, data: &self.packed };
        let side = self.lidar.config().bev.side() as i64;
        let (bev, _) = self.lidar.process(&cloud, None).map_err(|e| anyhow::anyhow!("lidar: {e}"))?;
        let counts: Vec<u8> = bev.iter().map(|v| (v * self.max_hits).round() as u8).collect();
        Ok((img, Tensor::from_slice(&counts).view([1, side, side])))
    }

    pub fn max_hits(&self) -> f32 {
        self.max_hits
    }
}

/// `Tensor::stack(rows, 0)`, freeing each row once it is copied: the peak is the stacked tensor plus one row, not
/// twice the cache (a 19k-frame cache with camera-shift twins is 12 GB; `stack` needed 24 and was OOM-killed).
/// `rows` must be non-empty and of one shape, kind and device.
pub fn stack_draining(rows: Vec<Tensor>) -> Tensor {
    let mut shape = vec![rows.len() as i64];
    shape.extend(rows[0].size());
    let out = Tensor::empty(shape.as_slice(), (rows[0].kind(), rows[0].device()));
    for (i, r) in rows.into_iter().enumerate() {
        out.get(i as i64).copy_(&r);
    }
    out
}

impl Cache {
    /// Load and preprocess every sample of `routes` on `jobs` threads, with a progress bar.
    pub fn build(routes: &[Route], image_hw: [i64; 2], jobs: usize, what: &str) -> Result<Self> {
        Self::build_with(routes, image_hw, jobs, what, false)
    }

    /// [`Cache::build`], with the camera-shift twins appended after the plain frames when `shifted`.
    pub fn build_with(routes: &[Route], image_hw: [i64; 2], jobs: usize, what: &str, shifted: bool) -> Result<Self> {
        if routes.is_empty() {
            bail!("no usable routes for {what}");
        }
        let bar = indicatif::ProgressBar::new(routes.len() as u64);
        bar.set_style(indicatif::ProgressStyle::with_template(&format!("{{bar:40}} {{pos}}/{{len}} {what} routes {{elapsed_precise}} eta {{eta}}")).unwrap());
        let next = std::sync::atomic::AtomicUsize::new(0);
        type Part = (Vec<Tensor>, Vec<Tensor>, Vec<f32>, Vec<f32>, Vec<f32>, Vec<Option<Tensor>>, Vec<Situation>);
        let parts: std::sync::Mutex<Vec<(usize, Result<(Part, Part)>)>> = Default::default();
        std::thread::scope(|sc| {
            for _ in 0..jobs.max(1) {
                sc.spawn(|| {
                    let mut pre = Preprocessor::new(image_hw);
                    loop {
                        let i = next.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                        if i >= routes.len() {
                            break;
                        }
                        let r = (|| -> Result<(Part, Part)> {
                            // Plain frames in `part`, twins in `twins`, so each route's twins line up after concatenation.
                            let (mut part, mut twins): (Part, Part) = Default::default();
                            for (s, twin) in load_route_with(&routes[i], shifted)? {
                                // One situation per frame: a twin's is its frame's, so the twins keep none.
                                part.6.push(s.situation);
                                for (s, p) in std::iter::once((s, &mut part)).chain(twin.map(|t| (t, &mut twins))) {
                                    let (img, bev) = pre.process(&s)?;
                                    p.0.push(img);
                                    p.1.push(bev);
                                    p.2.extend(s.target_point);
                                    p.3.push(s.speed);
                                    p.4.extend(s.waypoints.iter().flatten());
                                    p.5.push(s.bev_semantics.as_ref().map(|b| Tensor::from_slice(b).view([BEV_SIDE as i64, BEV_SIDE as i64])));
                                }
                            }
                            Ok((part, twins))
                        })();
                        bar.inc(1);
                        parts.lock().unwrap().push((i, r));
                    }
                });
            }
        });
        bar.finish();
        let mut parts = parts.into_inner().unwrap();
        parts.sort_by_key(|p| p.0);
        let (mut imgs, mut bevs, mut tps, mut sps, mut wps, mut sem, mut sits) = (vec![], vec![], vec![], vec![], vec![], vec![], vec![]);
        let mut all_twins = vec![];
        for (_, p) in parts {
            let (p, twins) = p?;
            imgs.extend(p.0);
            bevs.extend(p.1);
            tps.extend(p.2);
            sps.extend(p.3);
            wps.extend(p.4);
            sem.extend(p.5);
            sits.extend(p.6);
            all_twins.push(twins);
        }
        if imgs.is_empty() {
            bail!("{what}: the routes have no usable frames (each needs more than {} saved frames)", SKIP_FIRST + PRED_LEN + 1);
        }
        let frames = imgs.len() as i64;
        for t in all_twins {
            imgs.extend(t.0);
            bevs.extend(t.1);
            tps.extend(t.2);
            sps.extend(t.3);
            wps.extend(t.4);
            sem.extend(t.5);
        }
        let n = imgs.len() as i64;
        Ok(Self {
            images: stack_draining(imgs),
            bevs: stack_draining(bevs),
            target_points: Tensor::from_slice(&tps).view([n, 2]),
            speeds: Tensor::from_slice(&sps).view([n, 1]),
            waypoints: Tensor::from_slice(&wps).view([n, PRED_LEN as i64, 2]),
            // All or nothing: a dataset with labels on only some frames cannot supervise every batch.
            bev_labels: sem.iter().all(Option::is_some).then(|| stack_draining(sem.into_iter().flatten().collect())),
            situations: sits,
            frames,
            has_shifted: shifted,
        })
    }

    /// Frames (not counting camera-shift twins).
    pub fn len(&self) -> i64 {
        self.frames
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn meas(x: f64, y: f64, theta: f64) -> serde_json::Value {
        let (c, s) = (theta.cos(), theta.sin());
        serde_json::json!({"ego_matrix": [[c, -s, 0.0, x], [s, c, 0.0, y], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]})
    }

    #[test]
    fn shifted_frame_by_hand() {
        // Virtual ego 1 m right, turned 90° clockwise (facing CARLA +y): (0, 1) is its origin, (0, 3) 2 m ahead,
        // (1, 1) 1 m to its left (y' = −1).
        let f = |p| into_shifted_frame(p, 1.0, 90.0);
        let close = |a: [f32; 2], b: [f32; 2]| (a[0] - b[0]).abs() < 1e-5 && (a[1] - b[1]).abs() < 1e-5;
        assert!(close(f([0.0, 1.0]), [0.0, 0.0]));
        assert!(close(f([0.0, 3.0]), [2.0, 0.0]));
        assert!(close(f([1.0, 1.0]), [0.0, -1.0]));
        // Pure shift: a point 10 m ahead on the old centre line is 0.5 m to the left of a camera moved 0.5 m right.
        assert!(close(into_shifted_frame([10.0, 0.0], 0.5, 0.0), [10.0, -0.5]));
    }

    #[test]
    fn waypoint_labels_by_hand() {
        // Driving along CARLA world +y (θ = 90°) at 4 m/s, 0.25 s per frame: each label is 1 m further ahead, y 0.
        let ms: Vec<_> = (0..10).map(|i| meas(5.0, 10.0 + i as f64, std::f64::consts::FRAC_PI_2)).collect();
        let w = waypoint_labels(&ms, 0, Path::new("t")).unwrap();
        for (k, p) in w.iter().enumerate() {
            assert!((p[0] - (k + 1) as f32).abs() < 1e-5 && p[1].abs() < 1e-5, "{k}: {p:?}");
        }
        // A car 2 m to the ego's right stays at y = +2 in the ego frame (CARLA: y right): heading +x, the right is
        // world +y in CARLA's left-handed world.
        let mut ms: Vec<_> = (0..11).map(|_| meas(0.0, 0.0, 0.0)).collect();
        ms[3] = meas(3.0, 2.0, 0.0);
        let w = waypoint_labels(&ms, 2, Path::new("t")).unwrap();
        assert!((w[0][0] - 3.0).abs() < 1e-6 && (w[0][1] - 2.0).abs() < 1e-6);
        assert_eq!(sample_range(40), 10..31);
        assert_eq!(sample_range(12), 10..10);
    }

    #[test]
    fn draining_stack_is_torch_stack() {
        let rows: Vec<Tensor> = (0..5).map(|i| Tensor::arange(24, (Kind::Uint8, tch::Device::Cpu)).view([2, 3, 4]) * (i + 1)).collect();
        let want = Tensor::stack(&rows, 0);
        let got = stack_draining(rows);
        assert_eq!(got.size(), vec![5, 2, 3, 4]);
        assert_eq!(got.kind(), Kind::Uint8);
        assert!(got.equal(&want));
    }

    #[test]
    fn samples_whose_labels_hold_a_disturbed_interval_are_skipped() {
        // 40 frames, the control after frame 20 disturbed: sample i's labels are the drive over the intervals after
        // frames i..i+8, so i = 13..=20 go; of sample_range(40) = 10..31 that leaves 10..13 and 21..31.
        let mut ms: Vec<serde_json::Value> = (0..40).map(|_| serde_json::json!({"expert_perturbed": false})).collect();
        ms[20]["expert_perturbed"] = serde_json::json!(true);
        let want: Vec<usize> = (10..13).chain(21..31).collect();
        assert_eq!(sample_indices(&ms), want);
        // Without the field (TF++ data) nothing is skipped.
        let plain: Vec<serde_json::Value> = (0..40).map(|_| serde_json::json!({})).collect();
        assert_eq!(sample_indices(&plain), (10..31).collect::<Vec<_>>());
    }

    #[test]
    fn rollout_labels_replace_the_driven_future_and_a_dirty_or_malformed_one_is_refused() {
        // DAgger frames: the stored rollout is the label, whatever the driven future (here the car stands) or the
        // disturbance flags say; a null rollout (it ended in an infraction) drops the sample.
        let wps: Vec<[f64; 2]> = (1..=8).map(|k| [k as f64, -0.5 * k as f64]).collect();
        let mut ms: Vec<serde_json::Value> = (0..40).map(|_| serde_json::json!({"ego_matrix": [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]], "expert_perturbed": true, "expert_waypoints": wps})).collect();
        ms[15]["expert_waypoints"] = serde_json::Value::Null;
        let want: Vec<usize> = (10..31).filter(|&i| i != 15).collect();
        assert_eq!(sample_indices(&ms), want);
        let w = frame_labels(&ms, 12, Path::new("t")).unwrap();
        assert_eq!(w[7], [8.0, -4.0]);
        assert_eq!(waypoint_labels(&ms, 12, Path::new("t")).unwrap()[7], [0.0, 0.0]);
        ms[12]["expert_waypoints"] = serde_json::json!(wps[..7]);
        let e = frame_labels(&ms, 12, Path::new("route_x")).unwrap_err().to_string();
        assert!(e.contains("route_x") && e.contains("frame 12") && e.contains("expert_waypoints"), "{e}");
    }
}
