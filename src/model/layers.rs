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

    /// The per-channel scale γ/√(σ² + ε) and shift β − μ·scale it applies, in fp32.
    fn affine(&self) -> (Tensor, Tensor) {
        let f = |t: &Tensor| t.to_kind(Kind::Float);
        let scale = f(&self.weight) / (f(&self.running_var) + self.eps).sqrt();
        let shift = f(&self.bias) - f(&self.running_mean) * &scale;
        (scale, shift)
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
    /// stride, padding and groups, for the folded convolution.
    geometry: [i64; 3],
    /// For inference: the BN folded into the convolution's weight and a bias ([`Self::fold_batchnorm`]).
    folded: Option<(Tensor, Tensor)>,
}

impl ConvNormAct {
    pub fn new(p: nn::Path, c_in: i64, c_out: i64, k: i64, stride: i64, groups: i64, relu: bool) -> Self {
        let cfg = nn::ConvConfig { stride, padding: k / 2, groups, bias: false, ..Default::default() };
        Self { conv: nn::conv2d(&p / "conv", c_in, c_out, k, cfg), bn: BatchNorm2d::new(&p / "bn", c_out), relu, geometry: [stride, k / 2, groups], folded: None }
    }

    /// Fold the BN into the convolution for inference, as frozen BN is an affine map per output channel: one
    /// pass over the output instead of two. Computed in fp32 and stored in the weight's kind, so call it after any
    /// switch of precision. The BN parameters stay as they are (the folded copies are not in the VarStore), so
    /// training must not fold.
    pub fn fold_batchnorm(&mut self) {
        let (scale, shift) = tch::no_grad(|| self.bn.affine());
        let w = &self.conv.ws;
        let kind = w.kind();
        let folded = tch::no_grad(|| (w.to_kind(Kind::Float) * scale.view([-1, 1, 1, 1])).to_kind(kind));
        self.folded = Some((folded, shift.to_kind(kind)));
    }

    pub fn is_folded(&self) -> bool {
        self.folded.is_some()
    }
}

impl Module for ConvNormAct {
    fn forward(&self, x: &Tensor) -> Tensor {
        let y = match &self.folded {
            Some((w, b)) => {
                let [stride, padding, groups] = self.geometry;
                x.conv2d(w, Some(b), [stride, stride], [padding, padding], [1, 1], groups)
            }
            None => self.bn.forward(&self.conv.forward(x)),
        };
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

/// Multi-head attention on already projected q, k, v (B, T, D).
pub fn attention(q: &Tensor, k: &Tensor, v: &Tensor, n_heads: i64) -> Tensor {
    merge_heads(&attention_heads(&split_heads(q, n_heads), &split_heads(k, n_heads), &split_heads(v, n_heads)))
}

/// Queries at most this long go through two batched matmuls and a softmax instead of the fused kernel: PyTorch's
/// CPU flash attention splits work by query blocks, so a batch of many 8-token problems (the decoder's
/// self-attention, 512 of them at N = 128) costs it 5× what the matmuls do.
const SHORT_QUERY: i64 = 16;

/// Attention on (B, H, T, Dh) heads.
pub fn attention_heads(q: &Tensor, k: &Tensor, v: &Tensor) -> Tensor {
    let s = q.size();
    if s[2] <= SHORT_QUERY {
        let scale = 1.0 / (s[3] as f64).sqrt();
        return (q.matmul(&k.transpose(-1, -2)) * scale).softmax(-1, q.kind()).matmul(v);
    }
    Tensor::scaled_dot_product_attention::<Tensor>(q, k, v, None, 0.0, false, None, false)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rel_err(a: &Tensor, b: &Tensor) -> f64 {
        (a - b).abs().max().double_value(&[]) / b.abs().max().double_value(&[])
    }

    #[test]
    fn folded_batchnorm_computes_conv_then_bn() {
        tch::manual_seed(3);
        let vs = nn::VarStore::new(tch::Device::Cpu);
        // Grouped and strided, as RegNet's 3×3 convolutions are, with BN statistics far from the identity.
        let mut c = ConvNormAct::new(vs.root() / "c", 16, 32, 3, 2, 4, true);
        tch::no_grad(|| {
            c.bn.weight.copy_(&(Tensor::rand([32], (Kind::Float, tch::Device::Cpu)) * 2.0 + 0.1));
            c.bn.bias.copy_(&Tensor::randn([32], (Kind::Float, tch::Device::Cpu)));
            c.bn.running_mean.copy_(&Tensor::randn([32], (Kind::Float, tch::Device::Cpu)));
            c.bn.running_var.copy_(&(Tensor::rand([32], (Kind::Float, tch::Device::Cpu)) * 3.0 + 0.01));
        });
        let x = Tensor::randn([2, 16, 20, 24], (Kind::Float, tch::Device::Cpu));
        let plain = tch::no_grad(|| c.forward(&x));
        c.fold_batchnorm();
        let folded = tch::no_grad(|| c.forward(&x));
        assert_eq!(plain.size(), folded.size());
        let e = rel_err(&folded, &plain);
        assert!(e < 1e-6, "folded vs conv + BN: max error {e:.2e} of the largest value");
        assert!(plain.abs().max().double_value(&[]) > 1.0);
    }

    #[test]
    fn short_query_attention_matches_the_fused_kernel() {
        tch::manual_seed(4);
        let opts = (Kind::Float, tch::Device::Cpu);
        for (b, t_q, t_k) in [(512, 8, 8), (2, 16, 67), (1, 17, 67)] {
            let (q, k, v) = (Tensor::randn([b, 4, t_q, 24], opts), Tensor::randn([b, 4, t_k, 24], opts), Tensor::randn([b, 4, t_k, 24], opts));
            let fused = Tensor::scaled_dot_product_attention::<Tensor>(&q, &k, &v, None, 0.0, false, None, false);
            let e = rel_err(&attention_heads(&q, &k, &v), &fused);
            assert!(e < 1e-5, "({b}, {t_q}, {t_k}): max error {e:.2e}");
        }
    }
}
