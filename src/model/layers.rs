//! Small building blocks shared by the backbone and the denoiser, named like their PyTorch counterparts so that
//! weight paths mirror `state_dict` keys.
use tch::{nn, nn::Module, Kind, Tensor};

/// `nn.BatchNorm2d` with all five state-dict entries, `num_batches_tracked` included, so TF++ checkpoints load
/// strictly both ways. Always evaluated with running statistics: the backbone is frozen BN at inference and in our
/// fine-tuning (TF++ trains with batch 32 per GPU; 2-core batches are too small for batch statistics).
#[derive(Debug)]
pub struct BatchNorm2d {
    weight: Tensor,
    bias: Tensor,
    running_mean: Tensor,
    running_var: Tensor,
    eps: f64,
}

impl BatchNorm2d {
    pub fn new(p: nn::Path, c: i64) -> Self {
        let weight = p.ones("weight", &[c]);
        let bias = p.zeros("bias", &[c]);
        let running_mean = p.zeros_no_train("running_mean", &[c]);
        let running_var = p.ones_no_train("running_var", &[c]);
        let _ = p.add("num_batches_tracked", Tensor::zeros([], (Kind::Int64, p.device())), false);
        Self { weight, bias, running_mean, running_var, eps: 1e-5 }
    }
}

impl Module for BatchNorm2d {
    fn forward(&self, x: &Tensor) -> Tensor {
        x.batch_norm(
            Some(&self.weight),
            Some(&self.bias),
            Some(&self.running_mean),
            Some(&self.running_var),
            false,
            0.1,
            self.eps,
            true,
        )
    }
}

/// timm `ConvNormAct`: `conv` (no bias) → `bn` → optional ReLU.
#[derive(Debug)]
pub struct ConvNormAct {
    conv: nn::Conv2D,
    bn: BatchNorm2d,
    relu: bool,
}

impl ConvNormAct {
    pub fn new(p: nn::Path, c_in: i64, c_out: i64, k: i64, stride: i64, groups: i64, relu: bool) -> Self {
        let cfg = nn::ConvConfig { stride, padding: k / 2, groups, bias: false, ..Default::default() };
        Self { conv: nn::conv2d(&p / "conv", c_in, c_out, k, cfg), bn: BatchNorm2d::new(&p / "bn", c_out), relu }
    }
}

impl Module for ConvNormAct {
    fn forward(&self, x: &Tensor) -> Tensor {
        let y = self.bn.forward(&self.conv.forward(x));
        if self.relu {
            y.relu()
        } else {
            y
        }
    }
}

/// 1×1 convolution with bias.
pub fn conv1x1(p: nn::Path, c_in: i64, c_out: i64) -> nn::Conv2D {
    nn::conv2d(p, c_in, c_out, 1, Default::default())
}

/// 3×3 convolution with bias and padding 1.
pub fn conv3x3(p: nn::Path, c_in: i64, c_out: i64) -> nn::Conv2D {
    nn::conv2d(p, c_in, c_out, 3, nn::ConvConfig { padding: 1, ..Default::default() })
}

/// Linear layer initialised N(0, 0.02) with zero bias (GPT / minGPT init, used by TF++ and Chi et al.).
pub fn linear_gpt(p: nn::Path, d_in: i64, d_out: i64) -> nn::Linear {
    nn::linear(
        p,
        d_in,
        d_out,
        nn::LinearConfig { ws_init: nn::Init::Randn { mean: 0.0, stdev: 0.02 }, bs_init: Some(nn::Init::Const(0.0)), bias: true },
    )
}

pub fn layer_norm(p: nn::Path, d: i64) -> nn::LayerNorm {
    nn::layer_norm(p, vec![d], Default::default())
}

/// Bilinear resize with `align_corners=False`, as `F.interpolate(mode="bilinear")` in TF++.
pub fn resize_bilinear(x: &Tensor, h: i64, w: i64) -> Tensor {
    let s = x.size();
    if s[s.len() - 2] == h && s[s.len() - 1] == w {
        return x.shallow_clone();
    }
    x.upsample_bilinear2d([h, w], false, None, None)
}

/// Split (B, T, H·Dh) into heads: (B, H, T, Dh).
pub fn split_heads(x: &Tensor, n_heads: i64) -> Tensor {
    let (b, t, d) = x.size3().expect("split_heads expects (B, T, D)");
    x.view([b, t, n_heads, d / n_heads]).transpose(1, 2)
}

/// Merge heads back: (B, H, T, Dh) → (B, T, H·Dh).
pub fn merge_heads(x: &Tensor) -> Tensor {
    let (b, h, t, dh) = x.size4().expect("merge_heads expects (B, H, T, Dh)");
    x.transpose(1, 2).contiguous().view([b, t, h * dh])
}

/// Multi-head attention on already projected q, k, v (B, T, D), with PyTorch's fused kernel.
pub fn attention(q: &Tensor, k: &Tensor, v: &Tensor, n_heads: i64) -> Tensor {
    let o = Tensor::scaled_dot_product_attention::<Tensor>(
        &split_heads(q, n_heads),
        &split_heads(k, n_heads),
        &split_heads(v, n_heads),
        None,
        0.0,
        false,
        None,
        false,
    );
    merge_heads(&o)
}
