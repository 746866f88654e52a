//! Batches and losses: DDPM x0 loss (paper Eq. 3) on `m` noisy copies of each label per backbone pass, and TF++'s
//! auxiliary BEV semantic cross-entropy on the camera-visible pixels.
use super::cache::Cache;
use crate::dataset::{camera_visible, BEV_SIDE, CAMERA_FOV_DEG, CAMERA_POS};
use crate::model::Model;
use tch::{Device, Kind, Tensor};

pub struct Batch {
    pub image: Tensor,
    pub lidar: Tensor,
    pub tp: Tensor,
    pub speed: Tensor,
    /// (B, 6) one-hot driving command.
    pub command: Tensor,
    pub wps: Tensor,
    /// (B, 256, 256) int64 BEV class ids, `IGNORE` outside the camera's view.
    pub bev: Option<Tensor>,
}

/// Cross-entropy's ignore index: TF++ labels the BEV pixels outside the camera frustum −1 and ignores them.
pub const IGNORE: i64 = -100;

/// TF++'s `valid_bev_pixels` for our camera rig, (256, 256) bool.
pub fn visible_mask(dev: Device) -> Tensor {
    let m: Vec<u8> = camera_visible(CAMERA_FOV_DEG, CAMERA_POS[0]).into_iter().map(u8::from).collect();
    let side = BEV_SIDE as i64;
    Tensor::from_slice(&m).view([side, side]).to_kind(Kind::Bool).to_device(dev)
}

/// Cross-entropy targets from u8 class ids: int64, `IGNORE` where the camera does not see.
pub fn bev_targets(labels: &Tensor, visible: &Tensor) -> Tensor {
    labels.to_kind(Kind::Int64).where_scalarother(visible, IGNORE)
}

pub fn batch(c: &Cache, idx: &[i64], dev: Device, max_hits: f64, visible: Option<&Tensor>) -> Batch {
    let i = Tensor::from_slice(idx);
    let bev = match (&c.bev_labels, visible) {
        (Some(l), Some(v)) => Some(bev_targets(&l.index_select(0, &i).to_device(dev), v)),
        _ => None,
    };
    Batch {
        image: c.images.index_select(0, &i).to_device(dev).to_kind(Kind::Float),
        lidar: (c.bevs.index_select(0, &i).to_kind(Kind::Float) / max_hits).to_device(dev),
        tp: c.target_points.index_select(0, &i).to_device(dev),
        speed: c.speeds.index_select(0, &i).to_device(dev),
        command: c.commands.index_select(0, &i).to_device(dev),
        wps: c.waypoints.index_select(0, &i).to_device(dev),
        bev,
    }
}

/// A batch's losses: the x0 loss (one k per frame, `m` noises per frame) and, when the batch has BEV labels and the
/// model the head, the BEV semantic cross-entropy.
pub struct Losses {
    pub x0: Tensor,
    pub bev: Option<Tensor>,
    /// BEV logits (B, 11, 256, 256), kept for validation metrics.
    pub bev_logits: Option<Tensor>,
}

impl Losses {
    pub fn total(&self, bev_weight: f64) -> Tensor {
        match &self.bev {
            Some(b) if bev_weight > 0.0 => &self.x0 + b * bev_weight,
            _ => self.x0.shallow_clone(),
        }
    }
}

pub fn loss(model: &Model, b: &Batch, m: i64, metric: bool) -> Losses {
    loss_on(model, &model.net.encode(&b.image, &b.lidar, &b.tp, &b.speed, &b.command), b, m, metric)
}

/// [`loss`] on a batch already encoded (validation samples candidates from the same encoding).
pub fn loss_on(model: &Model, enc: &crate::model::FrameEncoding, b: &Batch, m: i64, metric: bool) -> Losses {
    let net = &model.net;
    let bsz = b.wps.size()[0];
    let dev = b.wps.device();
    let k = Tensor::randint(net.schedule.train_steps() as i64, [bsz], (Kind::Int64, dev));
    let eps = Tensor::randn([bsz * m, b.wps.size()[1], 2], (Kind::Float, dev));
    let x0_loss = x0_loss(net, &enc.memory, &b.wps, &k, &eps, metric);
    let bev_logits = b.bev.as_ref().and_then(|_| net.bev_semantic_logits(&enc.backbone.lidar_features));
    let bev = bev_logits.as_ref().zip(b.bev.as_ref()).map(|(l, t)| l.cross_entropy_loss::<Tensor>(t, None, tch::Reduction::Mean, IGNORE, 0.0));
    Losses { x0: x0_loss, bev, bev_logits }
}

/// The DDPM x0 loss (paper Eq. 3) for label trajectories `wps` (B, 8, 2; metres), one diffusion step `k` (B) per
/// frame and `m` = eps.rows / B noises `eps` (B·m, 8, 2) per frame, row `i·m + j` being frame `i`'s `j`-th: the mean
/// squared error of the predicted x0 in normalised units, weighted per waypoint when `metric`.
pub fn x0_loss(net: &crate::model::EnDfuser, memory: &crate::model::FrameMemory, wps: &Tensor, k: &Tensor, eps: &Tensor, metric: bool) -> Tensor {
    let m = eps.size()[0] / wps.size()[0];
    let x0 = net.normalize(wps).repeat_interleave_self_int(m, Some(0), None);
    let x_t = net.schedule.add_noise(&x0, eps, &k.repeat_interleave_self_int(m, Some(0), None));
    let sq = (net.predict_x0(memory, &x_t, k) - x0).square();
    match if metric { net.metric_loss_weights(wps.device()) } else { None } {
        Some(w) => (sq * w).mean(Kind::Float),
        None => sq.mean(Kind::Float),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::BEV_CLASSES;
    use crate::train::validate::bev_iou_counts;

    #[test]
    fn the_bev_loss_ignores_what_the_camera_does_not_see() {
        let visible = visible_mask(Device::Cpu);
        // Labels: class 1 (road) everywhere. Logits: confidently right (class 1) on visible pixels, confidently wrong
        // (class 9) elsewhere. Only visible pixels count, so the loss is that of a right answer at margin 10:
        // −log(e¹⁰ / (e¹⁰ + 10)) = log(1 + 10 e⁻¹⁰) ≈ 4.54e-4.
        let labels = Tensor::ones([2, 256, 256], (Kind::Uint8, Device::Cpu));
        let t = bev_targets(&labels, &visible);
        let hot = |c: i64| Tensor::zeros([2, 11, 256, 256], (Kind::Float, Device::Cpu)).index_fill(1, &Tensor::from_slice(&[c]), 10.0);
        let v = visible.to_kind(Kind::Float).view([1, 1, 256, 256]);
        let logits: Tensor = hot(1) * &v + hot(9) * (v.ones_like() - &v);
        let l = f64::try_from(logits.cross_entropy_loss::<Tensor>(&t, None, tch::Reduction::Mean, IGNORE, 0.0)).unwrap();
        let want = (1.0 + 10.0 * (-10f64).exp()).ln();
        assert!((l - want).abs() < 1e-6, "{l} vs {want}");
        // With the camera mask off, the wrong pixels count too.
        let all = bev_targets(&labels, &visible.ones_like());
        let l_all = f64::try_from(logits.cross_entropy_loss::<Tensor>(&all, None, tch::Reduction::Mean, IGNORE, 0.0)).unwrap();
        assert!(l_all > 5.0, "{l_all}");
        // IoU bookkeeping: perfect on the visible pixels → class 1 IoU 1, no other class present.
        let mut acc = [(0.0, 0.0); BEV_CLASSES];
        bev_iou_counts(&logits, &t, &mut acc);
        assert_eq!(acc[1].0, acc[1].1);
        assert!(acc.iter().enumerate().all(|(c, a)| c == 1 || a.1 == 0.0), "{acc:?}");
    }
}
