//! `TransfuserBackbone` (TF++ `team_code/transfuser.py`): two RegNet encoders fused by a GPT after every stage.
//!
//! Parameter paths are exactly the TF++ `state_dict` keys (`image_encoder.*`, `lidar_encoder.*`,
//! `transformers.{i}.*`, `lidar_channel_to_img.{i}`, `img_channel_to_lidar.{i}`, `c5_conv`, `up_conv5`, `up_conv4`).
use super::config::BackboneConfig;
use super::fusion::Gpt;
use super::layers::{conv1x1, conv3x3, resize_bilinear};
use super::regnet::RegNet;
use tch::{nn, nn::Module, Kind, Tensor};

/// TF++'s BEV FPN head. Not on the planning path: it feeds the auxiliary BEV semantic head in training, and it is
/// built for the `tfpp` preset so TF++ checkpoints load strictly.
#[derive(Debug)]
struct BevFpn {
    c5_conv: nn::Conv2D,
    up_conv5: nn::Conv2D,
    up_conv4: nn::Conv2D,
    out_size: [i64; 2],
}

impl BevFpn {
    fn forward(&self, lidar_features: &Tensor) -> Tensor {
        let p5 = self.c5_conv.forward(lidar_features).relu();
        let (_, _, h, w) = p5.size4().unwrap();
        let p4 = self.up_conv5.forward(&resize_bilinear(&p5, 2 * h, 2 * w)).relu();
        self.up_conv4.forward(&resize_bilinear(&p4, self.out_size[0], self.out_size[1])).relu()
    }
}

/// Everything the backbone computes for one batch, stage by stage (for parity checks) and at the end.
#[derive(Debug)]
pub struct BackboneOutput {
    /// Per stage i: the image branch after fusion i, (B, C_i, H, W).
    pub stage_image: Vec<Tensor>,
    /// Per stage i: the LiDAR branch after fusion i.
    pub stage_lidar: Vec<Tensor>,
    /// The final LiDAR-branch features, (B, C_4, 8, 8) for tfpp: what the planner attends to.
    pub lidar_features: Tensor,
    /// The final image-branch features, (B, C_4, 8, 32) for tfpp.
    pub image_grid: Tensor,
}

#[derive(Debug)]
pub struct TransfuserBackbone {
    image_encoder: RegNet,
    lidar_encoder: RegNet,
    transformers: Vec<Gpt>,
    lidar_channel_to_img: Vec<nn::Conv2D>,
    img_channel_to_lidar: Vec<nn::Conv2D>,
    fpn: Option<BevFpn>,
    cfg: BackboneConfig,
    imagenet_mean: Tensor,
    imagenet_std: Tensor,
}

impl TransfuserBackbone {
    /// Fold both encoders' BatchNorms into their convolutions (inference only).
    pub fn fold_batchnorm(&mut self) {
        self.image_encoder.fold_batchnorm();
        self.lidar_encoder.fold_batchnorm();
    }

    pub fn is_folded(&self) -> bool {
        self.image_encoder.stem.is_folded()
    }

    pub fn new(p: nn::Path, cfg: &BackboneConfig) -> Self {
        let image_encoder = RegNet::new(&p / "image_encoder", 3, &cfg.image_encoder);
        let lidar_encoder = RegNet::new(&p / "lidar_encoder", 1, &cfg.lidar_encoder);
        let mut transformers = Vec::new();
        let mut l2i = Vec::new();
        let mut i2l = Vec::new();
        for i in 0..4 {
            let ci = cfg.image_encoder.widths[i];
            let cl = cfg.lidar_encoder.widths[i];
            transformers.push(Gpt::new(
                &p / "transformers" / i,
                ci,
                cfg.fusion_layers,
                cfg.fusion_heads,
                cfg.fusion_block_exp,
                cfg.img_anchors,
                cfg.lidar_anchors,
            ));
            l2i.push(conv1x1(&p / "lidar_channel_to_img" / i, cl, ci));
            i2l.push(conv1x1(&p / "img_channel_to_lidar" / i, ci, cl));
        }
        let fpn = cfg.bev_fpn.then(|| {
            let c = cfg.bev_channels;
            BevFpn {
                c5_conv: conv1x1(&p / "c5_conv", cfg.lidar_encoder.widths[3], c),
                up_conv5: conv3x3(&p / "up_conv5", c, c),
                up_conv4: conv3x3(&p / "up_conv4", c, c),
                // bev_down_sample_factor 4: 256 / 4 = 64 cells of 1 m.
                out_size: [cfg.lidar_size[0] / 4, cfg.lidar_size[1] / 4],
            }
        });
        let dev = p.device();
        Self {
            image_encoder,
            lidar_encoder,
            transformers,
            lidar_channel_to_img: l2i,
            img_channel_to_lidar: i2l,
            fpn,
            cfg: cfg.clone(),
            imagenet_mean: Tensor::from_slice(&[0.485f32, 0.456, 0.406]).view([1, 3, 1, 1]).to_device(dev),
            imagenet_std: Tensor::from_slice(&[0.229f32, 0.224, 0.225]).view([1, 3, 1, 1]).to_device(dev),
        }
    }

    /// TF++ `fuse_features`: pool both branches to their anchors, GPT, project back, upsample, add residually.
    fn fuse(&self, i: usize, image: &Tensor, lidar: &Tensor) -> (Tensor, Tensor) {
        let [ih, iw] = self.cfg.img_anchors;
        let [lh, lw] = self.cfg.lidar_anchors;
        let img_tok = image.adaptive_avg_pool2d([ih, iw]);
        let lid_tok = self.lidar_channel_to_img[i].forward(&lidar.adaptive_avg_pool2d([lh, lw]));
        let (img_out, lid_out) = self.transformers[i].forward(&img_tok, &lid_tok);
        let lid_out = self.img_channel_to_lidar[i].forward(&lid_out);
        let (_, _, h, w) = image.size4().unwrap();
        let image = image + resize_bilinear(&img_out, h, w);
        let (_, _, h, w) = lidar.size4().unwrap();
        let lidar = lidar + resize_bilinear(&lid_out, h, w);
        (image, lidar)
    }

    /// image: (B, 3, H, W) RGB in 0..255; lidar: (B, 1, 256, 256) BEV histogram.
    pub fn forward(&self, image: &Tensor, lidar: &Tensor) -> BackboneOutput {
        self.forward_with(image, lidar, false)
    }

    /// [`Self::forward`], the two encoders' stem and stages side by side on two threads when `parallel`
    /// ([`super::parallel::join`]; the fusion joins them after each stage). Identical results.
    pub fn forward_with(&self, image: &Tensor, lidar: &Tensor, parallel: bool) -> BackboneOutput {
        // Normalise in fp32, then run in the weights' dtype (fp16 when half precision is on).
        let kind = self.dtype();
        let image = image.to_kind(Kind::Float);
        let mut img = if self.cfg.normalize_imagenet {
            (image / 255.0 - &self.imagenet_mean) / &self.imagenet_std
        } else {
            image
        }
        .to_kind(kind);
        let mut lid = lidar.to_kind(kind);
        let branches = |img: Tensor, lid: Tensor, image_part: &dyn Module, lidar_part: &dyn Module| -> (Tensor, Tensor) {
            if parallel {
                let (l, i) = super::parallel::join(&(lidar_part, lid), |(m, x)| m.forward(x), || image_part.forward(&img));
                (i, l)
            } else {
                (image_part.forward(&img), lidar_part.forward(&lid))
            }
        };
        (img, lid) = branches(img, lid, &self.image_encoder.stem, &self.lidar_encoder.stem);
        let mut stage_image = Vec::with_capacity(4);
        let mut stage_lidar = Vec::with_capacity(4);
        for i in 0..4 {
            (img, lid) = branches(img, lid, &self.image_encoder.stages[i], &self.lidar_encoder.stages[i]);
            (img, lid) = self.fuse(i, &img, &lid);
            stage_image.push(img.shallow_clone());
            stage_lidar.push(lid.shallow_clone());
        }
        BackboneOutput { stage_image, stage_lidar, lidar_features: lid, image_grid: img }
    }

    /// TF++'s BEV feature map (`bev_channels` × 64 × 64, for the BEV semantic head), if the FPN is built.
    pub fn bev_features(&self, lidar_features: &Tensor) -> Option<Tensor> {
        self.fpn.as_ref().map(|f| f.forward(lidar_features))
    }

    pub fn config(&self) -> &BackboneConfig {
        &self.cfg
    }

    /// The dtype the weights are in.
    pub fn dtype(&self) -> Kind {
        self.transformers[0].dtype()
    }
}
