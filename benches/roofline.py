"""Distance to the limit: FLOPs per frame for each model and stage, this CPU's attainable GFLOP/s (GEMM and
convolution microbenchmarks through the same libtorch), and each stage's achieved / attainable, from one run of
`endfuser bench` per model.

    .venv/bin/python benches/roofline.py [--threads 2] [--out results/roofline_cpu.json]

FLOPs count multiply-adds as 2 and leave out element-wise work, pooling and interpolation: the backbone's with
PyTorch's FlopCounterMode on the reference model (endfuser_torch.model); the decoder's per DDIM step written out
(`decoder_step_flops`) as the Rust runtime computes it: the cross-attention keys and values of the frame's memory
once per frame, everything else per candidate, attention products included. (FlopCounterMode is no check there: it
counts neither the attention products of nn.MultiheadAttention nor, inside nn.TransformerDecoderLayer, the
feed-forward.)
"""
import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
import torch.nn.functional as F
import yaml
from torch.utils.flop_counter import FlopCounterMode

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from endfuser_torch import model as M  # noqa: E402

sys.path.insert(0, str(ROOT / "tools"))
from machine import cpu_label  # noqa: E402

BIN = ROOT / "target" / "release" / "endfuser"


def median_s(f, runs=15, warmup=3):
    for _ in range(warmup):
        f()
    t = []
    for _ in range(runs):
        t0 = time.perf_counter()
        f()
        t.append(time.perf_counter() - t0)
    return statistics.median(t)


def attainable():
    """GFLOP/s of fp32 GEMMs (a large square one and the decoder's shapes) and 3x3 convolutions (the backbone's)."""
    out = {}
    with torch.no_grad():
        # Square GEMMs and the decoders' shapes (N·8 = 1024 query rows; lite d = 96, tfpp d = 256).
        for m, k, n in [(1024, 1024, 1024), (2048, 2048, 2048), (1024, 96, 288), (1024, 96, 192), (1024, 256, 768), (1024, 256, 1024), (1024, 1024, 256)]:
            a, b = torch.randn(m, k), torch.randn(k, n)
            out[f"gemm {m}x{k}x{n}"] = 2 * m * k * n / median_s(lambda: a @ b, runs=30, warmup=5) / 1e9
        # Dense and grouped 3x3 and 1x1 convolutions at the RegNets' widths.
        for c, hw, groups, k in [(64, 64, 1, 3), (96, 32, 1, 3), (216, 32, 9, 3), (576, 16, 24, 3), (256, 64, 1, 1), (576, 16, 1, 1)]:
            x, w = torch.randn(1, c, hw, hw), torch.randn(c, c // groups, k, k)
            out[f"conv{k}x{k} {c}ch {hw}x{hw} g{groups}"] = 2 * c * (c // groups) * k * k * hw * hw / median_s(lambda: F.conv2d(x, w, padding=k // 2, groups=groups), runs=30, warmup=5) / 1e9
    return out


def backbone_flops(cfg):
    net = M.EnDfuserRef(cfg).eval()
    h, w = cfg["backbone"]["image_size"]
    with torch.no_grad(), FlopCounterMode(display=False) as fc:
        net.backbone(torch.rand(1, 3, h, w) * 255, torch.rand(1, 1, 256, 256))
    return fc.get_total_flops()


def decoder_step_flops(cfg, n):
    """One DDIM step for N candidates, as the Rust runtime does it."""
    dc = cfg["denoiser"]
    d, L, ff, w = dc["d_model"], dc["n_layers"], dc["ff_mult"] * dc["d_model"], dc["n_waypoints"]
    a, b = cfg["backbone"]["lidar_anchors"]
    t = a * b + 3  # BEV tokens, target point, speed, step
    per_candidate = 2 * w * 2 * d + 2 * w * d * 2  # input embedding, head
    per_candidate += L * (
        2 * w * d * 3 * d + 2 * 2 * w * w * d + 2 * w * d * d  # self-attention: QKV, scores and values, out
        + 2 * w * d * d + 2 * 2 * w * t * d + 2 * w * d * d  # cross-attention: Q, scores and values, out
        + 2 * 2 * w * d * ff  # feed-forward
    )
    per_frame = L * 2 * t * d * 2 * d  # cross-attention keys and values of the memory
    return n * per_candidate + per_frame


def bench(preset, only, threads, runs):
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "b.json"
        src = ["--weights", str(ROOT / "weights" / "lite.safetensors")] if preset == "lite" else ["--init-random", preset]
        subprocess.run([str(BIN), "bench", *src, "--threads", str(threads), "--only", only, "--runs", str(runs), "--warmup", "2", "--json", str(out)],
                       check=True, capture_output=True)
        return json.loads(out.read_text())["rows"][0]["stage_median_ms"]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    peak = attainable()
    gemm = max(v for k, v in peak.items() if k.startswith("gemm"))
    conv = max(v for k, v in peak.items() if k.startswith("conv"))
    res = {"cpu": cpu_label(), "threads": a.threads, "attainable_gflops": peak, "stages": []}
    for preset, only, runs in [("lite", "2,128", 20), ("tfpp", "2,128", 3)]:
        cfg = yaml.safe_load(subprocess.run([str(BIN), "config", preset], capture_output=True, text=True, check=True).stdout)
        ms = bench(preset, only, a.threads, runs)
        steps, n = map(int, only.split(","))
        for stage, flops, limit, kind in [("backbone", backbone_flops(cfg), conv, "conv"), ("decoder", steps * decoder_step_flops(cfg, n), gemm, "gemm")]:
            achieved = flops / (ms[stage] / 1e3) / 1e9
            res["stages"].append({"preset": preset, "stage": stage, "steps": steps, "n": n, "gflop": flops / 1e9, "median_ms": ms[stage],
                                  "achieved_gflops": achieved, "attainable_gflops": limit, "bound": kind, "ratio": achieved / limit})
    print(f"CPU: {res['cpu']}, {a.threads} threads; attainable fp32 GFLOP/s: GEMM {gemm:.1f}, 3x3 convolution {conv:.1f}")
    print("| model | stage | GFLOP / frame | median ms | achieved GFLOP/s | attainable | achieved / attainable |")
    print("|---|---|---|---|---|---|---|")
    for s in res["stages"]:
        print(f"| {s['preset']} | {s['stage']} ({s['steps']} steps, N={s['n']}) | {s['gflop']:.2f} | {s['median_ms']:.1f} | {s['achieved_gflops']:.1f} | "
              f"{s['attainable_gflops']:.1f} ({s['bound']}) | {100 * s['ratio']:.0f} % |")
    print("microbenchmarks:", ", ".join(f"{k} {v:.1f}" for k, v in peak.items()))
    if a.out:
        a.out.write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
