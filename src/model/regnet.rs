//! RegNetY encoder in timm 0.6.7's layout (`stem`, `s1..s4`, `bM.conv{1,2,3}`, `se.fc{1,2}`, `downsample`).
//!
//! Only the trunk is built (no head): TF++ creates it with `features_only=True` and steps through the stages itself,
//! fusing after each one.
use super::config::RegNetConfig;
use super::layers::ConvNormAct;
use tch::{nn, nn::Module, Tensor};

/// Squeeze-and-excitation gate: mean-pool → 1×1 conv → ReLU → 1×1 conv → sigmoid, multiplied onto the input.
#[derive(Debug)]
struct SqueezeExcite {
    fc1: nn::Conv2D,
    fc2: nn::Conv2D,
}

impl SqueezeExcite {
    fn new(p: nn::Path, c: i64, rd: i64) -> Self {
        Self { fc1: super::layers::conv1x1(&p / "fc1", c, rd), fc2: super::layers::conv1x1(&p / "fc2", rd, c) }
    }
}

impl Module for SqueezeExcite {
    /// The 1×1 convolutions act on a 1×1 map, so they run as matrix products: libtorch sends a 1×1 input to its
    /// slow generic convolution.
    fn forward(&self, x: &Tensor) -> Tensor {
        let (b, c) = (x.size()[0], x.size()[1]);
        let s = x.mean_dim([2i64, 3].as_slice(), false, None);
        let fc = |conv: &nn::Conv2D, v: &Tensor| v.linear(&conv.ws.flatten(1, -1), conv.bs.as_ref());
        let g = fc(&self.fc2, &fc(&self.fc1, &s).relu()).sigmoid();
        x * g.view([b, c, 1, 1])
    }
}

/// timm regnet `Bottleneck` (bottleneck ratio 1): 1×1 → grouped 3×3 (carries the stride) → SE → 1×1 → + shortcut → ReLU.
#[derive(Debug)]
struct Bottleneck {
    conv1: ConvNormAct,
    conv2: ConvNormAct,
    se: SqueezeExcite,
    conv3: ConvNormAct,
    /// 1×1 strided conv + BN on the first block of a stage; identity otherwise.
    downsample: Option<ConvNormAct>,
}

impl Bottleneck {
    fn new(p: nn::Path, c_in: i64, c_out: i64, stride: i64, cfg: &RegNetConfig) -> Self {
        let groups = c_out / cfg.group_width;
        let se_rd = (c_in as f64 * cfg.se_ratio).round() as i64;
        let downsample = (c_in != c_out || stride != 1).then(|| ConvNormAct::new(&p / "downsample", c_in, c_out, 1, stride, 1, false));
        Self {
            conv1: ConvNormAct::new(&p / "conv1", c_in, c_out, 1, 1, 1, true),
            conv2: ConvNormAct::new(&p / "conv2", c_out, c_out, 3, stride, groups, true),
            se: SqueezeExcite::new(&p / "se", c_out, se_rd),
            conv3: ConvNormAct::new(&p / "conv3", c_out, c_out, 1, 1, 1, false),
            downsample,
        }
    }

    fn fold_batchnorm(&mut self) {
        for c in [&mut self.conv1, &mut self.conv2, &mut self.conv3].into_iter().chain(self.downsample.as_mut()) {
            c.fold_batchnorm();
        }
    }
}

impl Module for Bottleneck {
    fn forward(&self, x: &Tensor) -> Tensor {
        let y = self.conv3.forward(&self.se.forward(&self.conv2.forward(&self.conv1.forward(x))));
        let shortcut = match &self.downsample {
            Some(d) => d.forward(x),
            None => x.shallow_clone(),
        };
        (y + shortcut).relu()
    }
}

/// One stage: a sequence of bottlenecks, the first with stride 2.
#[derive(Debug)]
pub struct Stage {
    blocks: Vec<Bottleneck>,
}

impl Module for Stage {
    fn forward(&self, x: &Tensor) -> Tensor {
        self.blocks.iter().fold(x.shallow_clone(), |h, b| b.forward(&h))
    }
}

/// The encoder trunk: `stem` then `stages[0..4]` (named `s1..s4`).
#[derive(Debug)]
pub struct RegNet {
    pub stem: ConvNormAct,
    pub stages: Vec<Stage>,
}

impl RegNet {
    pub fn new(p: nn::Path, in_chans: i64, cfg: &RegNetConfig) -> Self {
        let stem = ConvNormAct::new(&p / "stem", in_chans, cfg.stem_width, 3, 2, 1, true);
        let mut c_in = cfg.stem_width;
        let mut stages = Vec::with_capacity(4);
        for (si, (&w, &d)) in cfg.widths.iter().zip(cfg.depths.iter()).enumerate() {
            let sp = &p / format!("s{}", si + 1);
            let blocks = (0..d)
                .map(|bi| {
                    let stride = if bi == 0 { 2 } else { 1 };
                    let b = Bottleneck::new(&sp / format!("b{}", bi + 1), c_in, w, stride, cfg);
                    c_in = w;
                    b
                })
                .collect();
            stages.push(Stage { blocks });
        }
        Self { stem, stages }
    }

    /// Fold every BatchNorm into its convolution (inference only; see [`ConvNormAct::fold_batchnorm`]).
    pub fn fold_batchnorm(&mut self) {
        self.stem.fold_batchnorm();
        self.stages.iter_mut().flat_map(|s| s.blocks.iter_mut()).for_each(Bottleneck::fold_batchnorm);
    }
}
