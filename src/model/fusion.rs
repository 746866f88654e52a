//! TF++ `GPT` fusion transformer: image and LiDAR anchor tokens in one sequence, pre-norm blocks, `ln_f`.
use super::layers::{attention, layer_norm, linear_gpt};
use tch::{nn, nn::Module, Tensor};

/// TF++ `SelfAttention`: separate `key`/`query`/`value` projections and `proj`.
#[derive(Debug)]
struct SelfAttention {
    key: nn::Linear,
    query: nn::Linear,
    value: nn::Linear,
    proj: nn::Linear,
    n_head: i64,
}

impl SelfAttention {
    fn new(p: nn::Path, c: i64, n_head: i64) -> Self {
        Self {
            key: linear_gpt(&p / "key", c, c),
            query: linear_gpt(&p / "query", c, c),
            value: linear_gpt(&p / "value", c, c),
            proj: linear_gpt(&p / "proj", c, c),
            n_head,
        }
    }
}

impl Module for SelfAttention {
    fn forward(&self, x: &Tensor) -> Tensor {
        let y = attention(&self.query.forward(x), &self.key.forward(x), &self.value.forward(x), self.n_head);
        self.proj.forward(&y)
    }
}

/// Pre-norm block: x += attn(ln1(x)); x += mlp(ln2(x)), MLP = Linear → ReLU → Linear (`mlp.0`, `mlp.2`).
#[derive(Debug)]
struct Block {
    ln1: nn::LayerNorm,
    ln2: nn::LayerNorm,
    attn: SelfAttention,
    mlp0: nn::Linear,
    mlp2: nn::Linear,
}

impl Block {
    fn new(p: nn::Path, c: i64, n_head: i64, exp: i64) -> Self {
        Self {
            ln1: layer_norm(&p / "ln1", c),
            ln2: layer_norm(&p / "ln2", c),
            attn: SelfAttention::new(&p / "attn", c, n_head),
            mlp0: linear_gpt(&p / "mlp" / "0", c, exp * c),
            mlp2: linear_gpt(&p / "mlp" / "2", exp * c, c),
        }
    }
}

impl Module for Block {
    fn forward(&self, x: &Tensor) -> Tensor {
        let x = x + self.attn.forward(&self.ln1.forward(x));
        let m = self.mlp2.forward(&self.mlp0.forward(&self.ln2.forward(&x)).relu());
        x + m
    }
}

#[derive(Debug)]
pub struct Gpt {
    pos_emb: Tensor,
    blocks: Vec<Block>,
    ln_f: nn::LayerNorm,
    img_anchors: [i64; 2],
    lidar_anchors: [i64; 2],
}

impl Gpt {
    pub fn new(p: nn::Path, c: i64, n_layer: i64, n_head: i64, exp: i64, img_anchors: [i64; 2], lidar_anchors: [i64; 2]) -> Self {
        let n_tokens = img_anchors[0] * img_anchors[1] + lidar_anchors[0] * lidar_anchors[1];
        let pos_emb = p.zeros("pos_emb", &[1, n_tokens, c]);
        let blocks = (0..n_layer).map(|i| Block::new(&p / "blocks" / i, c, n_head, exp)).collect();
        Self { pos_emb, blocks, ln_f: layer_norm(&p / "ln_f", c), img_anchors, lidar_anchors }
    }

    pub fn dtype(&self) -> tch::Kind {
        self.pos_emb.kind()
    }

    /// image (B, C, Hi, Wi) and lidar (B, C, Hl, Wl) anchor grids → the same grids after fusion.
    pub fn forward(&self, image: &Tensor, lidar: &Tensor) -> (Tensor, Tensor) {
        let (b, c, _, _) = image.size4().expect("image grid is (B, C, H, W)");
        let n_img = self.img_anchors[0] * self.img_anchors[1];
        // Row-major token order over (H, W), image tokens first.
        let tokens = Tensor::cat(&[image.flatten(2, 3).transpose(1, 2), lidar.flatten(2, 3).transpose(1, 2)], 1);
        let mut x = tokens + &self.pos_emb;
        for blk in &self.blocks {
            x = blk.forward(&x);
        }
        let x = self.ln_f.forward(&x);
        let img = x.narrow(1, 0, n_img).transpose(1, 2).reshape([b, c, self.img_anchors[0], self.img_anchors[1]]);
        let n_lid = self.lidar_anchors[0] * self.lidar_anchors[1];
        let lid = x.narrow(1, n_img, n_lid).transpose(1, 2).reshape([b, c, self.lidar_anchors[0], self.lidar_anchors[1]]);
        (img, lid)
    }
}
