//! TF++-layout samples run through the node's own preprocessing ([`ImagePreprocessor`], [`LidarPreprocessor`]):
//! what the model sees of a collected frame, for checking another loader (endfuser_torch's) against it.
use crate::dataset::reader::{load_route_with, RawSample, Route};
use crate::dataset::{BEV_SIDE, PRED_LEN, SKIP_FIRST};
use crate::preprocess::{CloudView, Encoding, ImagePreprocessor, ImageView, LidarConfig, LidarPreprocessor};
use anyhow::{bail, Result};
use tch::{Kind, Tensor};

/// Preprocessed samples, stored compactly: the model-size image as u8 (the bilinear-aa resize rounded, at most
/// half a grey level from the float the node computes), the BEV as hit counts (the histogram is count / 5, so the
/// u8 counts are exact).
pub struct SampleSet {
    pub images: Tensor,
    pub bevs: Tensor,
    /// (N, 2) CARLA ego, m; (N, 1) m/s; (N, 8, 2) CARLA ego, m.
    pub target_points: Tensor,
    pub speeds: Tensor,
    /// (N, 6) one-hot of TF++'s driving command (the measurements' `command`).
    pub commands: Tensor,
    pub waypoints: Tensor,
    /// (N, 256, 256) u8 BEV semantic class ids, when every frame (and twin) has its label.
    pub bev_labels: Option<Tensor>,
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
        Self { image: ImagePreprocessor::default(), lidar: LidarPreprocessor::new(lidar), image_hw, max_hits, fields: crate::preprocess::lidar::xyzi_fields(), packed: vec![] }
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
            let q = crate::frames::carla_xyz_to_ros(*p);
            for v in [q[0] - mount[0] as f32, q[1] - mount[1] as f32, q[2] - mount[2] as f32, 0.0] {
                self.packed.extend_from_slice(&v.to_le_bytes());
            }
        }
        let cloud = CloudView::unorganized(&self.fields, 16, &self.packed);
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
/// twice the set (a 19k-frame set with camera-shift twins is 12 GB; `stack` needed 24 and was OOM-killed).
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

impl SampleSet {
    /// Load and preprocess every sample of `routes` on `jobs` threads, with a progress bar.
    pub fn build(routes: &[Route], image_hw: [i64; 2], jobs: usize, what: &str) -> Result<Self> {
        Self::build_with(routes, image_hw, jobs, what, false)
    }

    /// [`SampleSet::build`], with the camera-shift twins appended after the plain frames when `shifted`.
    pub fn build_with(routes: &[Route], image_hw: [i64; 2], jobs: usize, what: &str, shifted: bool) -> Result<Self> {
        if routes.is_empty() {
            bail!("no usable routes for {what}");
        }
        let bar = indicatif::ProgressBar::new(routes.len() as u64);
        bar.set_style(indicatif::ProgressStyle::with_template(&format!("{{bar:40}} {{pos}}/{{len}} {what} routes {{elapsed_precise}} eta {{eta}}")).unwrap());
        let next = std::sync::atomic::AtomicUsize::new(0);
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
                                for (s, p) in std::iter::once((s, &mut part)).chain(twin.map(|t| (t, &mut twins))) {
                                    let (img, bev) = pre.process(&s)?;
                                    p.images.push(img);
                                    p.bevs.push(bev);
                                    p.target_points.extend(s.target_point);
                                    p.speeds.push(s.speed);
                                    p.commands.push(s.command);
                                    p.waypoints.extend(s.waypoints.iter().flatten());
                                    p.bev_labels.push(s.bev_semantics.as_ref().map(|b| Tensor::from_slice(b).view([BEV_SIDE as i64, BEV_SIDE as i64])));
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
        let mut all = Part::default();
        let mut all_twins = vec![];
        for (_, p) in parts {
            let (p, twins) = p?;
            all.append(p);
            all_twins.push(twins);
        }
        if all.images.is_empty() {
            bail!("{what}: the routes have no usable frames (each needs more than {} saved frames)", SKIP_FIRST + PRED_LEN + 1);
        }
        let frames = all.images.len() as i64;
        for t in all_twins {
            all.append(t);
        }
        let n = all.images.len() as i64;
        Ok(Self {
            images: stack_draining(all.images),
            bevs: stack_draining(all.bevs),
            target_points: Tensor::from_slice(&all.target_points).view([n, 2]),
            speeds: Tensor::from_slice(&all.speeds).view([n, 1]),
            commands: crate::model::command_one_hot(&all.commands, tch::Device::Cpu),
            waypoints: Tensor::from_slice(&all.waypoints).view([n, PRED_LEN as i64, 2]),
            // All or nothing: a dataset with labels on only some frames cannot supervise every batch.
            bev_labels: all.bev_labels.iter().all(Option::is_some).then(|| stack_draining(all.bev_labels.into_iter().flatten().collect())),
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

/// The samples of some routes, in the order they are loaded.
#[derive(Default)]
struct Part {
    images: Vec<Tensor>,
    bevs: Vec<Tensor>,
    target_points: Vec<f32>,
    speeds: Vec<f32>,
    commands: Vec<i64>,
    waypoints: Vec<f32>,
    bev_labels: Vec<Option<Tensor>>,
}

impl Part {
    fn append(&mut self, other: Part) {
        self.images.extend(other.images);
        self.bevs.extend(other.bevs);
        self.target_points.extend(other.target_points);
        self.speeds.extend(other.speeds);
        self.commands.extend(other.commands);
        self.waypoints.extend(other.waypoints);
        self.bev_labels.extend(other.bev_labels);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draining_stack_is_torch_stack() {
        let rows: Vec<Tensor> = (0..5).map(|i| Tensor::arange(24, (Kind::Uint8, tch::Device::Cpu)).view([2, 3, 4]) * (i + 1)).collect();
        let want = Tensor::stack(&rows, 0);
        let got = stack_draining(rows);
        assert_eq!(got.size(), vec![5, 2, 3, 4]);
        assert_eq!(got.kind(), Kind::Uint8);
        assert!(got.equal(&want));
    }
}
