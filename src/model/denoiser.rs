//! The planning half of EnDfuser: conditioning tokens ("enriched BEV features", Fig. 1b) and the diffusion
//! transformer decoder (Fig. 1c, after Chi et al.'s `TransformerForDiffusion`).
//!
//! Memory = [64 BEV tokens | target-point token | speed token | diffusion-step token]; with
//! `use_discrete_command` the speed token also carries the driving command, as TF++'s extra-sensor token does.
//! Everything except the step token depends only on the frame, so its cross-attention keys and values are projected
//! once per frame ([`FrameMemory`]) and shared by every candidate and every DDIM step. Candidates never get a copy
//! of the memory: all N·8 waypoint queries of a frame attend to the one memory in a single attention call.
use super::config::DenoiserConfig;
use super::layers::{attention, attention_heads, layer_norm, linear_gpt, merge_heads};
use tch::{nn, nn::Module, Kind, Tensor};

/// `nn.MultiheadAttention` parameter layout: packed `in_proj_weight` (3d × d) / `in_proj_bias`, then `out_proj`.
#[derive(Debug)]
struct MultiheadAttention {
    in_proj_weight: Tensor,
    in_proj_bias: Tensor,
    out_proj: nn::Linear,
    d: i64,
    n_heads: i64,
}

impl MultiheadAttention {
    fn new(p: nn::Path, d: i64, n_heads: i64) -> Self {
        let bound = (6.0 / (2.0 * d as f64)).sqrt(); // xavier_uniform over the packed weight, as PyTorch does
        Self {
            in_proj_weight: p.uniform("in_proj_weight", &[3 * d, d], -bound, bound),
            in_proj_bias: p.zeros("in_proj_bias", &[3 * d]),
            out_proj: linear_gpt(&p / "out_proj", d, d),
            d,
            n_heads,
        }
    }

    /// Project with rows [i·d, (i+1)·d) of the packed weight: 0 = query, 1 = key, 2 = value.
    fn project(&self, x: &Tensor, i: i64) -> Tensor {
        x.linear(&self.in_proj_weight.narrow(0, i * self.d, self.d), Some(&self.in_proj_bias.narrow(0, i * self.d, self.d)))
    }

    /// Query, key and value in one projection with the packed weight, as `nn.MultiheadAttention` does.
    fn self_attention(&self, x: &Tensor) -> Tensor {
        let (b, t, d) = x.size3().unwrap();
        let qkv = x.linear(&self.in_proj_weight, Some(&self.in_proj_bias)).view([b, t, 3, self.n_heads, d / self.n_heads]).permute([2, 0, 3, 1, 4]);
        let o = attention_heads(&qkv.get(0), &qkv.get(1), &qkv.get(2));
        self.out_proj.forward(&merge_heads(&o))
    }
}

/// Pre-norm `nn.TransformerDecoderLayer` (norm_first=True, GELU), parameter names included.
#[derive(Debug)]
struct DecoderLayer {
    self_attn: MultiheadAttention,
    multihead_attn: MultiheadAttention,
    linear1: nn::Linear,
    linear2: nn::Linear,
    norm1: nn::LayerNorm,
    norm2: nn::LayerNorm,
    norm3: nn::LayerNorm,
}

impl DecoderLayer {
    fn new(p: nn::Path, cfg: &DenoiserConfig) -> Self {
        let d = cfg.d_model;
        Self {
            self_attn: MultiheadAttention::new(&p / "self_attn", d, cfg.n_heads),
            multihead_attn: MultiheadAttention::new(&p / "multihead_attn", d, cfg.n_heads),
            linear1: linear_gpt(&p / "linear1", d, cfg.ff_mult * d),
            linear2: linear_gpt(&p / "linear2", cfg.ff_mult * d, d),
            norm1: layer_norm(&p / "norm1", d),
            norm2: layer_norm(&p / "norm2", d),
            norm3: layer_norm(&p / "norm3", d),
        }
    }

    /// x: (Bm·N, 8, d) waypoint tokens; (k, v): (Bm, T, d) memory keys/values of this layer.
    fn forward(&self, x: &Tensor, k: &Tensor, v: &Tensor) -> Tensor {
        let (bn, w, d) = x.size3().unwrap();
        let bm = k.size()[0];
        let x = x + self.self_attn.self_attention(&self.norm1.forward(x));
        // All N·8 queries of a frame against the frame's single memory: (Bm, N·8, d) × (Bm, T, d).
        let q = self.multihead_attn.project(&self.norm2.forward(&x), 0).reshape([bm, (bn / bm) * w, d]);
        let ca = attention(&q, k, v, self.multihead_attn.n_heads).reshape([bn, w, d]);
        let x = x + self.multihead_attn.out_proj.forward(&ca);
        let ff = self.linear2.forward(&self.linear1.forward(&self.norm3.forward(&x)).gelu("none"));
        x + ff
    }
}

/// Sequential(Linear, Mish, Linear) with PyTorch indices `.0` and `.2`.
#[derive(Debug)]
struct Mlp2 {
    l0: nn::Linear,
    l2: nn::Linear,
}

impl Mlp2 {
    fn new(p: nn::Path, d_in: i64, d_hidden: i64, d_out: i64, first: i64) -> Self {
        Self { l0: linear_gpt(&p / first, d_in, d_hidden), l2: linear_gpt(&p / (first + 2), d_hidden, d_out) }
    }
}

impl Module for Mlp2 {
    fn forward(&self, x: &Tensor) -> Tensor {
        self.l2.forward(&self.l0.forward(x).mish())
    }
}

/// Sinusoidal embedding of the diffusion step (Chi et al. `SinusoidalPosEmb`): [sin(k·f_i), cos(k·f_i)],
/// f_i = exp(−ln(10⁴)·i/(d/2 − 1)).
pub fn step_embedding(k: &Tensor, d: i64) -> Tensor {
    let half = d / 2;
    let f = (Tensor::arange(half, (Kind::Float, k.device())) * (-(10000f64.ln()) / (half - 1) as f64)).exp();
    let arg = k.to_kind(Kind::Float).unsqueeze(-1) * f.unsqueeze(0);
    Tensor::cat(&[arg.sin(), arg.cos()], -1)
}

/// Width of TF++'s command one-hot (`command_to_one_hot`).
pub const COMMANDS: i64 = 6;

/// Target point, speed (with the command) and diffusion-step embeddings.
#[derive(Debug)]
pub struct Conditioning {
    tp_mlp: Mlp2,
    speed_mlp: Mlp2,
    step_mlp: Mlp2,
    /// Learned type embedding of the three condition tokens (TP, speed, step).
    cond_pos_emb: Tensor,
    d: i64,
    tp_scale: f64,
    speed_scale: f64,
    use_command: bool,
}

impl Conditioning {
    pub fn new(p: nn::Path, cfg: &DenoiserConfig) -> Self {
        let d = cfg.d_model;
        Self {
            tp_mlp: Mlp2::new(&p / "tp_mlp", 2, d, d, 0),
            speed_mlp: Mlp2::new(&p / "speed_mlp", 1 + COMMANDS * i64::from(cfg.use_discrete_command), d, d, 0),
            // Index 0 of Chi's Sequential is the parameter-free SinusoidalPosEmb, hence `.1` and `.3`.
            step_mlp: Mlp2::new(&p / "step_mlp", d, 4 * d, d, 1),
            cond_pos_emb: p.zeros("cond_pos_emb", &[1, 3, d]),
            d,
            tp_scale: cfg.tp_scale,
            speed_scale: cfg.speed_scale,
            use_command: cfg.use_discrete_command,
        }
    }

    /// (B, 2) target point in metres (CARLA ego frame), (B, 1) speed in m/s and (B, 6) command one-hot
    /// ([`crate::planning::RoadOption::one_hot`]; read only with `use_discrete_command`) → (B, 2, d) tokens.
    pub fn frame_tokens(&self, target_point: &Tensor, speed: &Tensor, command: &Tensor) -> Tensor {
        let tp = self.tp_mlp.forward(&(target_point * self.tp_scale));
        let speed = speed * self.speed_scale;
        let sp = self.speed_mlp.forward(&if self.use_command { Tensor::cat(&[speed, command.to_kind(target_point.kind())], 1) } else { speed });
        Tensor::stack(&[tp, sp], 1) + self.cond_pos_emb.narrow(1, 0, 2)
    }

    /// (B,) diffusion steps → (B, 1, d) tokens.
    pub fn step_token(&self, k: &Tensor) -> Tensor {
        let kind = self.cond_pos_emb.kind();
        self.step_mlp.forward(&step_embedding(k, self.d).to_kind(kind)).unsqueeze(1) + self.cond_pos_emb.narrow(1, 2, 1)
    }
}

/// Per-frame memory with every layer's cross-attention keys and values already projected.
#[derive(Debug)]
pub struct FrameMemory {
    /// (Bm, T_frame, d): BEV tokens, TP token, speed token.
    pub tokens: Tensor,
    kv: Vec<(Tensor, Tensor)>,
}

impl FrameMemory {
    pub fn batch(&self) -> i64 {
        self.tokens.size()[0]
    }
}

/// Waypoint-token diffusion transformer with an x0 (clean trajectory) head.
#[derive(Debug)]
pub struct Denoiser {
    input_emb: nn::Linear,
    pos_emb: Tensor,
    layers: Vec<DecoderLayer>,
    ln_f: nn::LayerNorm,
    head: nn::Linear,
}

impl Denoiser {
    pub fn new(p: nn::Path, cfg: &DenoiserConfig) -> Self {
        Self {
            input_emb: linear_gpt(&p / "input_emb", 2, cfg.d_model),
            pos_emb: p.randn("pos_emb", &[1, cfg.n_waypoints, cfg.d_model], 0.0, 0.02),
            layers: (0..cfg.n_layers).map(|i| DecoderLayer::new(&p / "layers" / i, cfg)).collect(),
            ln_f: layer_norm(&p / "ln_f", cfg.d_model),
            head: linear_gpt(&p / "head", cfg.d_model, 2),
        }
    }

    /// Project the frame part of the memory for every layer: done once per frame.
    pub fn frame_memory(&self, tokens: Tensor) -> FrameMemory {
        let kv = self.layers.iter().map(|l| (l.multihead_attn.project(&tokens, 1), l.multihead_attn.project(&tokens, 2))).collect();
        FrameMemory { tokens, kv }
    }

    /// x_t: (Bm·N, 8, 2) normalised noisy trajectories, candidates of frame b at rows [b·N, (b+1)·N);
    /// step_token: (Bm, 1, d). Returns the predicted clean trajectories, normalised, (Bm·N, 8, 2).
    pub fn forward(&self, mem: &FrameMemory, x_t: &Tensor, step_token: &Tensor) -> Tensor {
        let mut x = self.input_emb.forward(&x_t.to_kind(self.pos_emb.kind())) + &self.pos_emb;
        for (layer, (k_frame, v_frame)) in self.layers.iter().zip(&mem.kv) {
            // The step token's K/V are the only per-step projections: one token per frame, not per candidate.
            let k = Tensor::cat(&[k_frame, &layer.multihead_attn.project(step_token, 1)], 1);
            let v = Tensor::cat(&[v_frame, &layer.multihead_attn.project(step_token, 2)], 1);
            x = layer.forward(&x, &k, &v);
        }
        self.head.forward(&self.ln_f.forward(&x))
    }
}
