"""Train EnDfuser in PyTorch at scale: the project's one trainer, under torchrun / DistributedDataParallel, with a
loader that streams the TF++ dataset layout from disk. The from-nothing recipe of the default weights runs it
(endfuser_torch.recipe).

    # one process (CPU or one GPU)
    python -m endfuser_torch.train --data DATA --out runs/torch_lite --preset lite
    # k processes: gloo on CPU, nccl on GPUs (one process per GPU)
    torchrun --standalone --nproc_per_node=k -m endfuser_torch.train --data DATA --out runs/x --device cuda --bf16
    # the cheap way to tfpp weights: a converted TF++ backbone (endfuser_torch.convert_tfpp), frozen
    torchrun ... -m endfuser_torch.train --preset tfpp --init-backbone tfpp_backbone.safetensors --freeze-backbone ...

What it keeps of the Rust trainer that made `weights/lite.safetensors` (removed since; see git history): the DDPM x0 loss (one step k per frame, `--noises-per-frame` noisy copies of
each label per backbone pass, mean squared error in normalised units), AdamW with amsgrad, TF++'s step schedule, the
colour jitter and ego-speed noise formulas, TF++'s camera-shift twin with probability `--shift-augment`, BatchNorm
with frozen statistics, the route split and the preprocessing (endfuser_torch.data checks it against the Rust
sample set). What differs: the random streams (the draws are PyTorch's), and each epoch drops its last partial batch so
that every step has the full global batch on every process.

Determinism: every random draw comes from generators seeded by (seed, epoch) for the frame order and twin choice and
by (seed, step) for the steps, noises and augmentation of the whole global batch, of which each process takes its
slice. So a k-process run computes the gradients of the 1-process run with the same `--batch-size` (the global
batch), and a resumed run continues the stopped one step for step.

Writes to --out: `checkpoint.pt` (model, AdamW state, position; committed whole), `metrics.jsonl` (the Rust trainer's
format), `curves.png`, and at the end `final.safetensors` + `final.yaml` through endfuser_torch.export, which refuses
to write unless the Rust runtime reproduces the PyTorch forward.
"""
import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
import torch.nn as nn
import torch.nn.functional as F
import yaml

from . import data as D
from . import model as M

ROOT = Path(__file__).resolve().parents[1]
BIN = ROOT / "target" / "release" / "endfuser"


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", nargs="+", action="extend", required=True, type=Path,
                    help="dataset roots (searched for TF++ route folders); given again, it adds roots")
    ap.add_argument("--val-data", nargs="*", default=[], type=Path, help="validation roots (default: every 10th route of --data)")
    ap.add_argument("--out", type=Path, default=Path("runs/torch"))
    ap.add_argument("--preset", default="lite", help="model preset, from `endfuser config PRESET` (the presets' one home)")
    ap.add_argument("--config", type=Path, help="a model config YAML instead of a preset")
    ap.add_argument("--init", type=Path,
                    help="start from these trained weights (.safetensors, config from the .yaml beside them unless --config): a fine-tune")
    ap.add_argument("--discrete-command", action="store_true",
                    help="feed the planner TF++'s driving command next to the speed (denoiser.use_discrete_command)")
    ap.add_argument("--epochs", type=int, default=10)
    ap.add_argument("--batch-size", type=int, default=16, help="the global batch: split evenly over the processes")
    ap.add_argument("--noises-per-frame", type=int, default=4)
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--weight-decay", type=float, default=0.01)
    ap.add_argument("--lr-milestones", type=lambda s: [int(x) for x in s.split(",") if x], default=[30, 40])
    ap.add_argument("--lr-gamma", type=float, default=0.1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--oversample-turns", type=int, default=0,
                    help="extra copies per epoch of every turning frame (target --turn-min-deg or more off the heading); 0 = off")
    ap.add_argument("--turn-min-deg", type=float, default=30.0, help="the target bearing (°, either side) from which a frame turns")
    ap.add_argument("--color-jitter", type=float, default=0.2)
    ap.add_argument("--shift-augment", type=float, default=0.5, help="chance of the camera-shift twin per sample (0 = off)")
    ap.add_argument("--speed-noise", type=float, default=1.0, help="std (m/s) of the noise on the ego-speed input")
    ap.add_argument("--bev-semantic-weight", type=float, default=0.0)
    ap.add_argument("--bev-semantic-balance", type=float, default=0.0,
                    help="instead of a fixed weight: keep the weighted BEV loss at this fraction of the x0 loss (LossBalance)")
    ap.add_argument("--init-backbone", type=Path, help="TF++ backbone safetensors (TF++ names), e.g. from convert_tfpp")
    ap.add_argument("--freeze-backbone", action="store_true", help="train only the planning part on a fixed backbone")
    ap.add_argument("--bf16", action="store_true", help="bf16 autocast for the forward passes (AMP)")
    ap.add_argument("--device", default="cpu", help="cpu or cuda (each process takes cuda:LOCAL_RANK)")
    ap.add_argument("--workers", type=int, default=2, help="loader processes per training process")
    ap.add_argument("--jpeg", choices=["pil", "exact"], default="pil",
                    help="camera decode: PIL (any JPEG; at most a few grey levels off the Rust decode on ~0.2 %% of values) "
                         "or the Rust decode bit for bit (baseline 4:4:4 JPEGs as `sim collect` writes; about 5x slower)")
    ap.add_argument("--threads", type=int, help="intra-op threads per process (default: cores / processes)")
    ap.add_argument("--all-routes", action="store_true")
    ap.add_argument("--frame-stride", type=int, default=1)
    ap.add_argument("--val-frames", type=int, default=256)
    ap.add_argument("--val-candidates", type=int, default=128)
    ap.add_argument("--val-steps", type=int, default=2)
    ap.add_argument("--max-steps", type=int, help="stop after this many optimiser steps (then checkpoint)")
    ap.add_argument("--checkpoint-every", type=int, default=0, help="also checkpoint every this many steps (0: per epoch only)")
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--no-export", action="store_true", help="skip the parity-gated export at the end")
    a = ap.parse_args(argv)
    if a.frame_stride < 1:
        ap.error("--frame-stride 0 would train on nothing")
    if a.oversample_turns < 0 or not 0.0 <= a.turn_min_deg <= 180.0:
        ap.error("--oversample-turns must be ≥ 0 and --turn-min-deg within [0, 180]")
    if a.init and a.init_backbone:
        ap.error("--init loads the whole model: --init-backbone would overwrite part of it")
    return a


# ---------------------------------------------------------------------------------------------- randomness
def generator(*key):
    """A CPU generator seeded from a tuple of ints, independent of the process that asks."""
    return torch.Generator().manual_seed(int(np.random.SeedSequence(list(key)).generate_state(1, np.uint64)[0] >> 1))


def epoch_plan(seed, epoch, frames, has_twins, shift_augment, batch, extra=None):
    """The epoch's global batches: a permutation of the frames and of the `extra` frame indices (the oversampled
    copies), each item replaced by its camera-shift twin (index + frames) with chance `shift_augment`, cut into
    full batches. Without `extra`, the draws are those of a plain permutation of the frames."""
    g = generator(seed, 1, epoch)
    base = torch.arange(frames) if extra is None or len(extra) == 0 else torch.cat([torch.arange(frames), torch.as_tensor(extra, dtype=torch.long)])
    n = len(base)
    order = base[torch.randperm(n, generator=g)]
    if has_twins and shift_augment > 0:
        order = order + frames * (torch.rand(n, generator=g) < shift_augment).long()
    steps = n // batch
    return order[: steps * batch].view(steps, batch)


def turn_frames(target_points, min_deg):
    """The frames whose target point lies `min_deg` or more to either side of the heading (CARLA ego frame: x
    forward, y right), the closed loop's missed turns."""
    tp = np.asarray(target_points, np.float64)
    bearing = np.degrees(np.arctan2(tp[:, 1], tp[:, 0]))
    return np.flatnonzero(np.abs(bearing) >= min_deg)


def step_draws(seed, step, batch, m, train_steps, color, speed_noise):
    """Everything random in one step, for the whole global batch."""
    g = generator(seed, 2, step)
    return {
        "k": torch.randint(train_steps, (batch,), generator=g),
        "eps": torch.randn(batch, m, 8, 2, generator=g),
        "brightness": torch.rand(batch, 1, 1, 1, generator=g) * (2 * color) + (1 - color),
        "contrast": torch.rand(batch, 1, 1, 1, generator=g) * (2 * color) + (1 - color),
        "gain": torch.rand(batch, 3, 1, 1, generator=g) * color + (1 - color / 2),
        "speed": torch.randn(batch, 1, generator=g) * speed_noise,
    }


def color_augment(img, d, amount):
    """The colour jitter (the Rust trainer's formula): per-sample contrast and brightness, per-channel gain, clamped to 0..255."""
    if amount <= 0:
        return img
    mean = img.mean((1, 2, 3), keepdim=True)
    return (((img - mean) * d["contrast"] + mean) * d["brightness"] * d["gain"]).clamp(0, 255)


# ---------------------------------------------------------------------------------------------- model
def model_config(a):
    if a.config:
        cfg = yaml.safe_load(a.config.read_text())
    elif a.init:
        side = a.init.with_suffix(".yaml")
        if not side.exists():
            sys.exit(f"--init {a.init}: no config {side} beside it (pass --config)")
        cfg = yaml.safe_load(side.read_text())
    else:
        r = subprocess.run([str(BIN), "config", a.preset], capture_output=True, text=True)
        if r.returncode != 0:
            sys.exit(f"endfuser config {a.preset}: {r.stderr.strip()}")
        cfg = yaml.safe_load(r.stdout)
    if a.discrete_command:
        cfg["denoiser"]["use_discrete_command"] = True
    return cfg


def init_model(cfg, seed):
    """The untrained model: PyTorch's default initialisation, seeded."""
    torch.manual_seed(seed)
    return M.EnDfuserRef(cfg)


def freeze_batchnorm(model):
    """The Rust model runs BatchNorm on its stored statistics in training too: keep every BatchNorm in eval mode."""
    for mod in model.modules():
        if isinstance(mod, nn.BatchNorm2d):
            mod.eval()


class TrainStep(nn.Module):
    """The losses of one (per-process) batch, as a module so that DistributedDataParallel sees one forward."""

    def __init__(self, net, freeze_backbone):
        super().__init__()
        self.net, self.freeze_backbone = net, freeze_backbone

    def forward(self, image, lidar, tp, speed, command, wps, k, eps, bev=None):
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.freeze_backbone):
            bb = self.net.backbone(image, lidar)
        mem = self.net.memory(bb["lidar_features"], tp, speed, command)
        out = {"x0": M.x0_loss(self.net, mem.float(), wps, k, eps.to(mem.dtype)).float()}
        if bev is not None:
            logits = self.net.bev_semantic(bb["bev_features"])
            out["bev"] = F.cross_entropy(logits.float(), bev, ignore_index=-100)
        return out


class LossBalance:
    """The BEV loss balance: weight = ratio · m_x0 / m_aux, with m the moving averages
    (decay 0.98, started at the first step's values) of the two detached losses, the global batch's under DDP."""
    DECAY = 0.98

    def __init__(self, ratio, ema=None):
        self.ratio, self.ema = ratio, ema

    def weight(self, x0, aux):
        if self.ema is None:
            m0, ma = x0, aux
        else:
            m0 = self.DECAY * self.ema[0] + (1 - self.DECAY) * x0
            ma = self.DECAY * self.ema[1] + (1 - self.DECAY) * aux
        self.ema = [m0, ma]
        return self.ratio * m0 / ma if ma > 0 and math.isfinite(ma) and math.isfinite(m0) else 0.0


def lr_at_epoch(a, epoch):
    return a.lr * a.lr_gamma ** sum(1 for m in a.lr_milestones if m <= epoch)


# ---------------------------------------------------------------------------------------------- validation
def candidate_speeds(t):
    """Algorithm 1's speed of trajectories (..., 8, 2): |wp1 − wp3| / 0.5 s."""
    return (t[..., 1, :] - t[..., 3, :]).norm(dim=-1) * 2.0


@torch.no_grad()
def validate(a, net, val_set, device):
    """Validation loss (one noise per frame), minADE / minFDE over DDIM candidates, ADE of a uniformly drawn
    candidate (the node's random selection), and the σ²_s distribution: the numbers of the Rust trainer's validation, kept for comparison."""
    n = min(len(val_set), a.val_frames)
    g = generator(a.seed, 3)
    rng = np.random.default_rng(a.seed)
    loss = min_ade = min_fde = sel_ade = 0.0
    s2 = []
    for start in range(0, n, 8):
        items = [val_set[i] for i in range(start, min(start + 8, n))]
        b = {k: torch.stack([it[k] for it in items]).to(device) for k in ("image", "lidar", "target_point", "speed", "command", "waypoints")}
        mem = net.encode(b["image"].float(), b["lidar"], b["target_point"], b["speed"], b["command"])
        k = torch.randint(net.cfg["diffusion"]["train_steps"], (len(items),), generator=g).to(device)
        loss += M.x0_loss(net, mem, b["waypoints"], k, torch.randn(len(items), 8, 2, generator=g).to(device)).item() * len(items)
        c = M.ddim_batch(net, mem, torch.randn(len(items) * a.val_candidates, 8, 2, generator=g).to(device), a.val_steps)
        c = c.view(len(items), a.val_candidates, 8, 2).cpu()
        d = (c - b["waypoints"].cpu()[:, None]).norm(dim=-1)
        min_ade += d.mean(-1).min(1).values.sum().item()
        min_fde += d[..., -1].min(1).values.sum().item()
        sel = torch.as_tensor(rng.integers(0, a.val_candidates, len(items)))
        sel_ade += d.mean(-1)[torch.arange(len(items)), sel].sum().item()
        s2 += candidate_speeds(c).var(1, unbiased=True).tolist()
    s2 = np.array(s2)
    return {"loss": loss / n, "min_ade": min_ade / n, "min_fde": min_fde / n, "selected_ade": sel_ade / n,
            "sigma2_s_mean": float(s2.mean()), "sigma2_s_median": float(np.median(s2)), "sigma2_s_p90": float(np.quantile(s2, 0.9))}


# ---------------------------------------------------------------------------------------------- checkpoints
def save_checkpoint(out, net, opt, pos):
    """Write the checkpoint beside, then move it over the old one, so that a kill leaves one whole checkpoint."""
    tmp = out / "checkpoint.pt.tmp"
    torch.save({"model": net.state_dict(), "optimizer": opt.state_dict(), **pos}, tmp)
    os.replace(tmp, out / "checkpoint.pt")


def trim_metrics(path, step):
    """Drop the rows logged after the checkpoint a resumed run starts from (they are logged again)."""
    if not path.exists():
        return
    rows = [line for line in path.read_text().splitlines() if line.strip() and json.loads(line)["step"] <= step]
    path.write_text("".join(r + "\n" for r in rows))


# ---------------------------------------------------------------------------------------------- main
def main(argv=None):
    a = parse_args(argv)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if a.batch_size % world:
        sys.exit(f"--batch-size {a.batch_size} does not split over {world} processes")
    device = torch.device(f"cuda:{local}" if a.device == "cuda" else a.device)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    if world > 1:
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    torch.set_num_threads(a.threads or max(1, (os.cpu_count() or 1) // world))
    lead = rank == 0
    a.out.mkdir(parents=True, exist_ok=True)
    cfg = model_config(a)

    train_routes, val_routes = D.split_routes(a.data, a.val_data, all_routes=a.all_routes, frame_stride=a.frame_stride)
    hw = cfg["backbone"]["image_size"]
    if a.bev_semantic_weight > 0 and a.bev_semantic_balance > 0:
        sys.exit("--bev-semantic-weight and --bev-semantic-balance both given: pass one")
    bev = a.bev_semantic_weight > 0 or a.bev_semantic_balance > 0
    if bev and not cfg.get("aux", {}).get("bev_semantic"):
        sys.exit("a BEV semantic loss is asked for, but the model has no BEV semantic head (aux.bev_semantic)")
    train_set = D.TfppDataset(train_routes, hw, twins=a.shift_augment > 0, bev=bev, jpeg=a.jpeg)
    val_set = D.TfppDataset(val_routes, hw, twins=False, bev=False, jpeg=a.jpeg)
    frames = train_set.frames

    net = init_model(cfg, a.seed).to(device)
    if a.init_backbone or a.init:
        from safetensors.torch import load_file

        if a.init:
            missing, unexpected = net.load_state_dict(load_file(a.init), strict=False)
            if missing or unexpected:
                sys.exit(f"--init {a.init}: tensors missing {missing[:5]}, unexpected {unexpected[:5]}")
        else:
            net.backbone.load_state_dict(load_file(a.init_backbone), strict=True)
    if a.freeze_backbone:
        net.backbone.requires_grad_(False)
    opt = torch.optim.AdamW([p for p in net.parameters() if p.requires_grad], lr=a.lr, weight_decay=a.weight_decay, amsgrad=True)
    pos = {"epoch": 0, "step": 0, "step_in_epoch": 0, "wall_s": 0.0, "bev_balance_ema": None}
    ckpt = a.out / "checkpoint.pt"
    metrics = a.out / "metrics.jsonl"
    if a.resume and ckpt.exists():
        c = torch.load(ckpt, map_location=device, weights_only=True)
        net.load_state_dict(c["model"])
        opt.load_state_dict(c["optimizer"])
        pos = {k: c.get(k, v) for k, v in pos.items()}
        if lead:
            trim_metrics(metrics, pos["step"])
            print(f"resuming from {ckpt} at epoch {pos['epoch']}, step {pos['step']}", file=sys.stderr)
    elif lead:
        metrics.unlink(missing_ok=True)
        (a.out / "train_args.json").write_text(json.dumps({k: str(v) if isinstance(v, Path) else v for k, v in vars(a).items()}, indent=2, default=str))
        (a.out / "config.yaml").write_text(yaml.safe_dump(cfg))
    balance = LossBalance(a.bev_semantic_balance, pos["bev_balance_ema"]) if a.bev_semantic_balance > 0 else None
    step_module = TrainStep(net, a.freeze_backbone)
    ddp = torch.nn.parallel.DistributedDataParallel(step_module, device_ids=[local] if device.type == "cuda" else None) if world > 1 else step_module
    per = a.batch_size // world
    extra = None
    if a.oversample_turns > 0:
        turns = turn_frames(train_set.target_points, a.turn_min_deg)
        extra = np.tile(turns, a.oversample_turns)
        if lead:
            print(f"{len(turns)} turning frames (target {a.turn_min_deg:g}° or more off), {a.oversample_turns} extra copies each per epoch", file=sys.stderr)
    if lead:
        print(f"{frames} training frames from {len(train_routes)} routes, {len(val_set)} validation frames from {len(val_routes)} routes; "
              f"{world} process(es) x {per} frames, {a.workers} loader workers each", file=sys.stderr)
    t0, wall0 = time.time(), pos["wall_s"]
    log = open(metrics, "a") if lead else None
    done = False
    while pos["epoch"] < a.epochs and not done:
        epoch = pos["epoch"]
        for g in opt.param_groups:
            g["lr"] = lr_at_epoch(a, epoch)
        plan = epoch_plan(a.seed, epoch, frames, train_set.twins, a.shift_augment, a.batch_size, extra)
        mine = plan[pos["step_in_epoch"]:, rank * per:(rank + 1) * per].tolist()
        loader = torch.utils.data.DataLoader(train_set, batch_sampler=mine, num_workers=a.workers, pin_memory=device.type == "cuda",
                                             persistent_workers=False)
        bar = None
        if lead:
            from tqdm import tqdm

            bar = tqdm(total=len(plan), initial=pos["step_in_epoch"], desc=f"epoch {epoch + 1}/{a.epochs}", dynamic_ncols=True)
        net.train()
        freeze_batchnorm(net)
        run_sum = run_bev = 0.0
        count = 0
        t_step = time.time()
        for b in loader:
            d = step_draws(a.seed, pos["step"], a.batch_size, a.noises_per_frame, cfg["diffusion"]["train_steps"], a.color_jitter, a.speed_noise)
            d = {k: v[rank * per:(rank + 1) * per].to(device, non_blocking=True) for k, v in d.items()}
            d["eps"] = d["eps"].flatten(0, 1)
            b = {k: v.to(device, non_blocking=True) for k, v in b.items()}
            image = color_augment(b["image"].float(), d, a.color_jitter)
            speed = (b["speed"] + d["speed"]).clamp_min(0) if a.speed_noise > 0 else b["speed"]
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=a.bf16):
                parts = ddp(image, b["lidar"], b["target_point"], speed, b["command"], b["waypoints"], d["k"], d["eps"], b.get("bev") if bev else None)
            # The global batch's losses, for the log and for the balance (which must weigh alike on every rank).
            logged = torch.stack([parts["x0"].detach(), parts["bev"].detach() if bev else parts["x0"].detach() * 0]).float()
            if world > 1:
                dist.all_reduce(logged)
                logged /= world
            bev_weight = a.bev_semantic_weight
            if balance is not None:
                bev_weight = balance.weight(*logged.tolist())
                pos["bev_balance_ema"] = balance.ema
            loss = parts["x0"] + bev_weight * parts["bev"] if bev else parts["x0"]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if not math.isfinite(logged[0].item()):
                sys.exit(f"the loss became {logged[0].item()} at step {pos['step']}")
            run_sum += logged[0].item()
            run_bev += logged[1].item()
            count += 1
            pos["step"] += 1
            pos["step_in_epoch"] += 1
            pos["wall_s"] = wall0 + time.time() - t0
            if lead:
                bar.update(1)
                if count % 10 == 0:
                    bar.set_postfix(loss=f"{run_sum / count:.4f}")
                    row = {"kind": "train", "epoch": epoch, "step": pos["step"], "loss": run_sum / count, "wall_s": pos["wall_s"],
                           "samples_per_s": 10 * a.batch_size / (time.time() - t_step)}
                    if bev:
                        row["bev_loss"] = run_bev / count
                        row["bev_weight"] = bev_weight
                    log.write(json.dumps(row) + "\n")
                    log.flush()
                    t_step = time.time()
            stop = a.max_steps is not None and pos["step"] >= a.max_steps
            if lead and (stop or (a.checkpoint_every and pos["step"] % a.checkpoint_every == 0)):
                save_checkpoint(a.out, net, opt, pos)
            if stop:
                done = True
                break
        if bar:
            bar.close()
        if done:
            break
        pos["epoch"] += 1
        pos["step_in_epoch"] = 0
        if lead:
            net.eval()
            v = validate(a, net, val_set, device)
            pos["wall_s"] = wall0 + time.time() - t0
            print(f"epoch {pos['epoch']}: train loss {run_sum / max(count, 1):.4f}, val loss {v['loss']:.4f}, minADE {v['min_ade']:.3f} m, "
                  f"minFDE {v['min_fde']:.3f} m, selected ADE {v['selected_ade']:.3f} m, σ²_s mean {v['sigma2_s_mean']:.3f}", file=sys.stderr)
            log.write(json.dumps({"kind": "val", "epoch": pos["epoch"], "step": pos["step"], "train_loss": run_sum / max(count, 1), "val": v,
                                  "wall_s": pos["wall_s"]}) + "\n")
            log.flush()
            save_checkpoint(a.out, net, opt, pos)
        if world > 1:
            dist.barrier()
    if lead:
        log.close()
        if any(json.loads(line)["kind"] == "val" for line in metrics.read_text().splitlines()):
            subprocess.run([sys.executable, str(ROOT / "tools" / "plot_training.py"), str(metrics), str(a.out / "curves.png")], check=False)
        if not a.no_export:
            from . import export

            export.export(net, cfg, a.out / "final.safetensors", val_set)
    if world > 1:
        dist.destroy_process_group()


if __name__ == "__main__":
    main()
