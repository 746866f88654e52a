//! Reading TF++-layout datasets (ours from `sim collect`, or the public TF++ data): route discovery, frame loading
//! and TF++'s future-waypoint labels, all in the CARLA ego frame (x forward, y right) as the files store them.
use anyhow::{bail, Context, Result};
use std::io::Read;
use std::path::{Path, PathBuf};

use super::{BEV_CLASSES, BEV_SIDE, PRED_LEN, ROLLOUT_LABELS, SKIP_FIRST};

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
            let expert_labelled = results.as_ref().is_some_and(|r| r["meta"]["labels"] == ROLLOUT_LABELS);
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
    /// TF++'s driving command: the CARLA road-option code of the previous target point (`command`).
    pub command: i64,
    pub waypoints: [[f32; 2]; PRED_LEN],
    /// TF++ BEV semantic label (`bev_semantics/%04d.png`, 256 × 256 class ids, LiDAR-histogram orientation), when the
    /// dataset has it.
    pub bev_semantics: Option<Vec<u8>>,
    /// The expert's hazard flags and junction flag at this frame (for oversampling and per-situation scores).
    pub situation: Situation,
}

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
    if let Some(c) = v.iter().find(|&&c| c as usize >= BEV_CLASSES) {
        bail!("{}: class id {c} out of range (TF++ has {} BEV classes)", path.display(), BEV_CLASSES);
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
            command: self.command,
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
                command: m["command"].as_i64().with_context(|| format!("{}: frame {i} has no integer command (TF++'s road-option code)", dir.display()))?,
                waypoints: frame_labels(ms, i, dir)?,
                bev_semantics: read_bev_semantics(&dir.join(format!("bev_semantics/{i:04}.png")))?,
                situation: Situation::of(m),
            })
        })
        .collect()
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
