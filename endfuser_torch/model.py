"""EnDfuser in PyTorch, written independently of the Rust/tch runtime: the reference for tensor-by-tensor parity
with it, and the model the PyTorch trainer (endfuser_torch.train) trains.

Written from ../shared/reference/tfpp.md and the paper, not translated from the Rust code:
- the RegNet encoders are timm's own `regnety_032` for the `tfpp` preset, and a plain PyTorch RegNet
  (`SimpleRegNet`, itself checked against timm in the tests) for other widths;
- the fusion GPT follows TF++'s `GPT` / `Block` / `SelfAttention`;
- the denoiser is built from stock `nn.TransformerDecoderLayer(norm_first=True)` with the memory *expanded* to
  every candidate (the naive way the Rust code deliberately avoids), and `nn.MultiheadAttention` inside it;
- the schedule and DDIM loop are written out in numpy / torch here.
"""
import math

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F


# ---------------------------------------------------------------- RegNet (timm layout) for arbitrary widths
class ConvNorm(nn.Module):
    def __init__(self, cin, cout, k, stride=1, groups=1, act=True):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, k, stride, k // 2, groups=groups, bias=False)
        self.bn = nn.BatchNorm2d(cout)
        self.act = act

    def forward(self, x):
        x = self.bn(self.conv(x))
        return F.relu(x) if self.act else x


class SE(nn.Module):
    def __init__(self, c, rd):
        super().__init__()
        self.fc1 = nn.Conv2d(c, rd, 1)
        self.fc2 = nn.Conv2d(rd, c, 1)

    def forward(self, x):
        return x * torch.sigmoid(self.fc2(F.relu(self.fc1(x.mean((2, 3), keepdim=True)))))


class Bottleneck(nn.Module):
    def __init__(self, cin, cout, stride, group_width, se_ratio):
        super().__init__()
        self.conv1 = ConvNorm(cin, cout, 1)
        self.conv2 = ConvNorm(cout, cout, 3, stride, cout // group_width)
        self.se = SE(cout, int(round(cin * se_ratio)))
        self.conv3 = ConvNorm(cout, cout, 1, act=False)
        self.downsample = ConvNorm(cin, cout, 1, stride, act=False) if (cin != cout or stride != 1) else None

    def forward(self, x):
        y = self.conv3(self.se(self.conv2(self.conv1(x))))
        return F.relu(y + (self.downsample(x) if self.downsample is not None else x))


class SimpleRegNet(nn.Module):
    def __init__(self, in_chans, enc):
        super().__init__()
        self.stem = ConvNorm(in_chans, enc["stem_width"], 3, 2)
        cin = enc["stem_width"]
        for i, (w, d) in enumerate(zip(enc["widths"], enc["depths"])):
            blocks = nn.Sequential()
            for b in range(d):
                blocks.add_module(f"b{b + 1}", Bottleneck(cin, w, 2 if b == 0 else 1, enc["group_width"], enc["se_ratio"]))
                cin = w
            setattr(self, f"s{i + 1}", blocks)


def make_encoder(in_chans, enc, use_timm):
    if use_timm:
        import timm

        return timm.create_model("regnety_032", features_only=True, pretrained=False, in_chans=in_chans)
    return SimpleRegNet(in_chans, enc)


# ---------------------------------------------------------------- TF++ fusion GPT
class SelfAttention(nn.Module):
    def __init__(self, c, n_head):
        super().__init__()
        self.key, self.query, self.value, self.proj = (nn.Linear(c, c) for _ in range(4))
        self.n_head = n_head

    def forward(self, x):
        b, t, c = x.shape
        h = self.n_head
        k = self.key(x).view(b, t, h, c // h).transpose(1, 2)
        q = self.query(x).view(b, t, h, c // h).transpose(1, 2)
        v = self.value(x).view(b, t, h, c // h).transpose(1, 2)
        att = (q @ k.transpose(-2, -1)) * (1.0 / math.sqrt(k.size(-1)))
        y = F.softmax(att, dim=-1) @ v
        return self.proj(y.transpose(1, 2).contiguous().view(b, t, c))


class Block(nn.Module):
    def __init__(self, c, n_head, exp):
        super().__init__()
        self.ln1, self.ln2 = nn.LayerNorm(c), nn.LayerNorm(c)
        self.attn = SelfAttention(c, n_head)
        self.mlp = nn.Sequential(nn.Linear(c, exp * c), nn.ReLU(True), nn.Linear(exp * c, c))

    def forward(self, x):
        x = x + self.attn(self.ln1(x))
        return x + self.mlp(self.ln2(x))


class GPT(nn.Module):
    def __init__(self, c, n_layer, n_head, exp, img_anchors, lidar_anchors):
        super().__init__()
        self.ia, self.la = img_anchors, lidar_anchors
        self.pos_emb = nn.Parameter(torch.zeros(1, ia_n(img_anchors) + ia_n(lidar_anchors), c))
        self.blocks = nn.Sequential(*[Block(c, n_head, exp) for _ in range(n_layer)])
        self.ln_f = nn.LayerNorm(c)

    def forward(self, img, lid):
        b, c = img.shape[:2]
        x = torch.cat([img.view(b, c, -1).permute(0, 2, 1), lid.view(b, c, -1).permute(0, 2, 1)], 1)
        x = self.ln_f(self.blocks(self.pos_emb + x))
        n = ia_n(self.ia)
        img_out = x[:, :n].view(b, self.ia[0], self.ia[1], c).permute(0, 3, 1, 2)
        lid_out = x[:, n:].view(b, self.la[0], self.la[1], c).permute(0, 3, 1, 2)
        return img_out, lid_out


def ia_n(a):
    return a[0] * a[1]


class Backbone(nn.Module):
    """TF++ TransfuserBackbone; module names equal the TF++ state_dict keys."""

    def __init__(self, cfg, use_timm):
        super().__init__()
        b = cfg["backbone"]
        self.cfg = b
        self.image_encoder = make_encoder(3, b["image_encoder"], use_timm)
        self.lidar_encoder = make_encoder(1, b["lidar_encoder"], use_timm)
        wi, wl = b["image_encoder"]["widths"], b["lidar_encoder"]["widths"]
        self.transformers = nn.ModuleList(
            GPT(wi[i], b["fusion_layers"], b["fusion_heads"], b["fusion_block_exp"], b["img_anchors"], b["lidar_anchors"]) for i in range(4)
        )
        self.lidar_channel_to_img = nn.ModuleList(nn.Conv2d(wl[i], wi[i], 1) for i in range(4))
        self.img_channel_to_lidar = nn.ModuleList(nn.Conv2d(wi[i], wl[i], 1) for i in range(4))
        if b["bev_fpn"]:
            c = b.get("bev_channels", 64)
            self.c5_conv = nn.Conv2d(wl[3], c, 1)
            self.up_conv5 = nn.Conv2d(c, c, 3, padding=1)
            self.up_conv4 = nn.Conv2d(c, c, 3, padding=1)

    def forward(self, image, lidar):
        mean = image.new_tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
        std = image.new_tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
        x = (image / 255.0 - mean) / std if self.cfg["normalize_imagenet"] else image
        y = lidar
        x, y = self.image_encoder.stem(x), self.lidar_encoder.stem(y)
        stages = []
        for i in range(4):
            x = getattr(self.image_encoder, f"s{i + 1}")(x)
            y = getattr(self.lidar_encoder, f"s{i + 1}")(y)
            ie = F.adaptive_avg_pool2d(x, tuple(self.cfg["img_anchors"]))
            le = self.lidar_channel_to_img[i](F.adaptive_avg_pool2d(y, tuple(self.cfg["lidar_anchors"])))
            io, lo = self.transformers[i](ie, le)
            lo = self.img_channel_to_lidar[i](lo)
            x = x + F.interpolate(io, size=x.shape[2:], mode="bilinear", align_corners=False)
            y = y + F.interpolate(lo, size=y.shape[2:], mode="bilinear", align_corners=False)
            stages.append((x, y))
        out = {"stages": stages, "lidar_features": y, "image_grid": x}
        if self.cfg["bev_fpn"]:
            p5 = F.relu(self.c5_conv(y))
            p4 = F.relu(self.up_conv5(F.interpolate(p5, scale_factor=2, mode="bilinear", align_corners=False)))
            out["bev_features"] = F.relu(self.up_conv4(F.interpolate(p4, size=(64, 64), mode="bilinear", align_corners=False)))
        return out


# ---------------------------------------------------------------- EnDfuser planning part
def sine_pos(h, w, npf):
    """DETR PositionEmbeddingSine(normalize=True): rows in channels [0, npf), columns in [npf, 2 npf)."""
    ones = torch.ones(1, h, w)
    y = ones.cumsum(1)
    x = ones.cumsum(2)
    eps, scale = 1e-6, 2 * math.pi
    y = y / (y[:, -1:, :] + eps) * scale
    x = x / (x[:, :, -1:] + eps) * scale
    dim_t = torch.arange(npf, dtype=torch.float32)
    dim_t = 10000 ** (2 * (dim_t // 2) / npf)
    px, py = x[..., None] / dim_t, y[..., None] / dim_t
    px = torch.stack((px[..., 0::2].sin(), px[..., 1::2].cos()), dim=4).flatten(3)
    py = torch.stack((py[..., 0::2].sin(), py[..., 1::2].cos()), dim=4).flatten(3)
    return torch.cat((py, px), dim=3).permute(0, 3, 1, 2)


def step_emb(k, d):
    half = d // 2
    f = torch.exp(torch.arange(half, dtype=torch.float32, device=k.device) * -(math.log(10000) / (half - 1)))
    a = k.float()[:, None] * f[None]
    return torch.cat([a.sin(), a.cos()], -1)


COMMANDS = 6  # TF++'s RoadOption one-hot: LEFT, RIGHT, STRAIGHT, LANEFOLLOW, CHANGELANELEFT, CHANGELANERIGHT


def command_one_hot(codes):
    """TF++ `command_to_one_hot` on CARLA RoadOption codes (B,): 1..6 → index code − 1; VOID (−1) and any other
    negative value → LANEFOLLOW; anything else → index 3 as well. Returns (B, 6) float32."""
    codes = torch.as_tensor(codes, dtype=torch.int64).reshape(-1)
    idx = torch.where((codes >= 1) & (codes <= COMMANDS), codes - 1, torch.full_like(codes, 3))
    return F.one_hot(idx, COMMANDS).float()


class Cond(nn.Module):
    def __init__(self, d, use_command=False):
        super().__init__()
        self.tp_mlp = nn.Sequential(nn.Linear(2, d), nn.Mish(), nn.Linear(d, d))
        # TF++'s extra-sensor token: speed, and with `use_discrete_command` the command one-hot after it.
        self.speed_mlp = nn.Sequential(nn.Linear(1 + COMMANDS * use_command, d), nn.Mish(), nn.Linear(d, d))
        # index 0 stands for the parameter-free sinusoidal embedding
        self.step_mlp = nn.Sequential(nn.Identity(), nn.Linear(d, 4 * d), nn.Mish(), nn.Linear(4 * d, d))
        self.cond_pos_emb = nn.Parameter(torch.zeros(1, 3, d))


class Denoiser(nn.Module):
    def __init__(self, dc):
        super().__init__()
        d = dc["d_model"]
        self.input_emb = nn.Linear(2, d)
        self.pos_emb = nn.Parameter(torch.zeros(1, dc["n_waypoints"], d))
        self.layers = nn.ModuleList(
            nn.TransformerDecoderLayer(d, dc["n_heads"], dc["ff_mult"] * d, dropout=0.0, activation="gelu", batch_first=True, norm_first=True)
            for _ in range(dc["n_layers"])
        )
        self.ln_f = nn.LayerNorm(d)
        self.head = nn.Linear(d, 2)


def uses_command(cfg) -> bool:
    return bool(cfg["denoiser"].get("use_discrete_command", False))


class EnDfuserRef(nn.Module):
    def __init__(self, cfg, use_timm=False):
        super().__init__()
        self.cfg = cfg
        d = cfg["denoiser"]["d_model"]
        self.backbone = Backbone(cfg, use_timm)
        self.change_channel = nn.Conv2d(cfg["backbone"]["lidar_encoder"]["widths"][3], d, 1)
        self.cond = Cond(d, uses_command(cfg))
        self.denoiser = Denoiser(cfg["denoiser"])
        if cfg.get("aux", {}).get("bev_semantic", False):
            # TF++ LidarCenterNet.bev_semantic_decoder.
            c = cfg["backbone"].get("bev_channels", 64)
            self.bev_semantic_decoder = nn.Sequential(nn.Conv2d(c, c, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(c, 11, 1))

    def bev_semantic(self, bev_features):
        return F.interpolate(self.bev_semantic_decoder(bev_features), size=(256, 256), mode="bilinear", align_corners=False)

    def memory(self, lidar_features, tp, speed, command=None):
        """command: (B, 6) one-hot (`command_one_hot`), used only by a model with `use_discrete_command`."""
        dc = self.cfg["denoiser"]
        d = dc["d_model"]
        h, w = self.cfg["backbone"]["lidar_anchors"]
        bev = (self.change_channel(lidar_features) + sine_pos(h, w, d // 2).to(lidar_features)).flatten(2).transpose(1, 2)
        tpt = self.cond.tp_mlp(tp * dc["tp_scale"])
        sp = speed * dc["speed_scale"]
        if uses_command(self.cfg):
            if command is None:
                raise ValueError("this model has use_discrete_command: pass the (B, 6) command one-hot")
            sp = torch.cat([sp, command.to(sp)], 1)
        spt = self.cond.speed_mlp(sp)
        return torch.cat([bev, torch.stack([tpt, spt], 1) + self.cond.cond_pos_emb[:, :2]], 1)

    def predict_x0(self, mem, x_t, k):
        """mem (1, T, d); x_t (N, 8, 2); k int. The memory is expanded to all N candidates."""
        n = x_t.shape[0]
        st = self.cond.step_mlp(step_emb(torch.tensor([k]), mem.shape[-1]))[:, None] + self.cond.cond_pos_emb[:, 2:]
        full = torch.cat([mem, st], 1).expand(n, -1, -1)
        x = self.denoiser.input_emb(x_t) + self.denoiser.pos_emb
        for layer in self.denoiser.layers:
            x = layer(x, full)
        return self.denoiser.head(self.denoiser.ln_f(x))


    # ------------------------------------------------------------ batched paths of the trainer
    def encode(self, image, lidar, tp, speed, command=None):
        """Memory tokens (B, T, d) of a batch: one backbone pass per frame, shared by all its noises and steps."""
        return self.memory(self.backbone(image, lidar)["lidar_features"], tp, speed, command)

    def predict_x0_batch(self, mem, x_t, k):
        """mem (B, T, d); k (B,) int64, one diffusion step per frame; x_t (B·m, 8, 2), row i·m + j being frame i's
        j-th noisy copy. The frame's memory and step token are repeated to its m copies."""
        m = x_t.shape[0] // mem.shape[0]
        st = self.cond.step_mlp(step_emb(k, mem.shape[-1]))[:, None] + self.cond.cond_pos_emb[:, 2:]
        full = torch.cat([mem, st], 1).repeat_interleave(m, 0)
        x = self.denoiser.input_emb(x_t) + self.denoiser.pos_emb
        for layer in self.denoiser.layers:
            x = layer(x, full)
        return self.denoiser.head(self.denoiser.ln_f(x))

    def normalize(self, wps):
        """Metres (CARLA ego frame) to the diffusion's normalised units: the x and y ranges map to [−1, 1]."""
        xr, yr = self.cfg["diffusion"]["x_range"], self.cfg["diffusion"]["y_range"]
        c = wps.new_tensor([(xr[0] + xr[1]) / 2, (yr[0] + yr[1]) / 2])
        h = wps.new_tensor([(xr[1] - xr[0]) / 2, (yr[1] - yr[0]) / 2])
        return (wps - c) / h

    def denormalize(self, x):
        xr, yr = self.cfg["diffusion"]["x_range"], self.cfg["diffusion"]["y_range"]
        c = x.new_tensor([(xr[0] + xr[1]) / 2, (yr[0] + yr[1]) / 2])
        h = x.new_tensor([(xr[1] - xr[0]) / 2, (yr[1] - yr[0]) / 2])
        return x * h + c


def x0_loss(model, mem, wps, k, eps):
    """The DDPM x0 objective (paper Eq. 3): labels `wps` (B, 8, 2; metres) noised to step `k` (B,) with `eps`
    (B·m, 8, 2), the mean squared error of the predicted x0 in normalised units."""
    m = eps.shape[0] // wps.shape[0]
    x0 = model.normalize(wps).repeat_interleave(m, 0)
    ab = torch.as_tensor(alphas_cumprod(model.cfg["diffusion"]["train_steps"]), dtype=x0.dtype, device=x0.device)[k]
    ab = ab.repeat_interleave(m, 0)[:, None, None]
    x_t = ab.sqrt() * x0 + (1 - ab).sqrt() * eps
    return (model.predict_x0_batch(mem, x_t, k) - x0).square().mean()


def ddim_batch(model, mem, noise, steps, clip=True):
    """`ddim` for a batch of frames: mem (B, T, d), noise (B·N, 8, 2) with frame i's N candidates in rows i·N ...;
    returns metres (CARLA ego frame)."""
    k_of = lambda k: torch.full((mem.shape[0],), k, dtype=torch.int64, device=mem.device)  # noqa: E731
    x = ddim_loop(lambda x, k: model.predict_x0_batch(mem, x, k_of(k)), noise, model.cfg["diffusion"]["train_steps"], steps, clip)
    return model.denormalize(x)


def alphas_cumprod(k_steps):
    ab = lambda t: np.cos((t + 0.008) / 1.008 * np.pi / 2) ** 2
    i = np.arange(k_steps)
    betas = np.minimum(1 - ab((i + 1) / k_steps) / ab(i / k_steps), 0.999)
    return np.cumprod(1 - betas)


def ddim_loop(predict, noise, train_steps, steps, clip=True):
    """η = 0 DDIM with trailing spacing, in normalised units; `predict(x, k)` is the network's x̂0 at step k."""
    acp = alphas_cumprod(train_steps)
    ks = (np.round(np.arange(train_steps, 0, -train_steps / steps)).astype(np.int64) - 1).tolist()
    x = noise
    for i, k in enumerate(ks):
        a = float(acp[k])
        ap = float(acp[ks[i + 1]]) if i + 1 < len(ks) else 1.0
        x0 = predict(x, k)
        if clip:
            x0 = x0.clamp(-1, 1)
        eps = (x - math.sqrt(a) * x0) / math.sqrt(1 - a)
        x = math.sqrt(ap) * x0 + math.sqrt(1 - ap) * eps
    return x


def ddim(model, mem, noise, steps, clip=True):
    """η = 0 DDIM with trailing spacing for one frame (the memory expanded to every candidate); returns metres (CARLA
    ego frame)."""
    x = ddim_loop(lambda x, k: model.predict_x0(mem, x, k), noise, model.cfg["diffusion"]["train_steps"], steps, clip)
    return model.denormalize(x)


def randomize_(module, seed):
    """Non-trivial weights everywhere, BatchNorm statistics included, so parity cannot pass by accident."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in module.state_dict().items():
            if p.dtype != torch.float32:
                continue
            if name.endswith("running_var"):
                p.copy_(0.5 + torch.rand(p.shape, generator=g))
            elif name.endswith("running_mean"):
                p.copy_(0.1 * torch.randn(p.shape, generator=g))
            elif p.dim() <= 1:  # biases, norm weights
                base = 1.0 if (name.endswith(".weight") and ("bn" in name or "ln" in name or "norm" in name)) else 0.0
                p.copy_(base + 0.05 * torch.randn(p.shape, generator=g))
            else:
                fan_in = p[0].numel() if p.dim() > 1 else p.numel()
                p.copy_(torch.randn(p.shape, generator=g) / math.sqrt(max(fan_in, 1)))
