"""How much a compiled graph would buy: the PyTorch reference backbone in eager mode against the same module traced,
frozen and passed through `torch.jit.optimize_for_inference` (oneDNN layouts, convolution + BatchNorm + ReLU fused),
alternating rounds in one process, the same input and threads. Our Rust backbone runs at eager's speed
(`benches/side_by_side.py`), so the ratio is what running such a graph from Rust (tch's CModule) could gain.

    .venv/bin/python benches/torchscript_frozen.py --preset lite --rounds 6 --runs 10 [--json results/torchscript_frozen_lite_cpu.json]

`lite` uses the shipped weights, `tfpp` a seeded random init.
"""
import argparse
import json
import statistics
import subprocess
import sys
import time
import warnings
from pathlib import Path

import torch
import yaml
from safetensors.torch import load_file

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from endfuser_torch import model as ref  # noqa: E402

sys.path.insert(0, str(ROOT / "tools"))
from machine import cpu_label  # noqa: E402

BIN = ROOT / "target" / "release" / "endfuser"


class LidarFeatures(torch.nn.Module):
    """The backbone's planning output only: a traceable single tensor."""

    def __init__(self, backbone):
        super().__init__()
        self.backbone = backbone

    def forward(self, image, lidar):
        return self.backbone(image, lidar)["lidar_features"]


def median_ms(fn, x, runs):
    ts = []
    with torch.no_grad():
        fn(*x)
        for _ in range(runs):
            t = time.perf_counter()
            fn(*x)
            ts.append((time.perf_counter() - t) * 1e3)
    return statistics.median(ts)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="lite", choices=["lite", "tfpp"])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    cfg = yaml.safe_load(subprocess.run([str(BIN), "config", a.preset], capture_output=True, text=True, check=True).stdout)
    net = ref.EnDfuserRef(cfg, use_timm=a.preset == "tfpp").eval()
    if a.preset == "lite":
        net.load_state_dict(load_file(ROOT / "weights" / "lite.safetensors"))
    else:
        ref.randomize_(net.backbone, 2)
    g = torch.Generator().manual_seed(0)
    h, w = cfg["backbone"]["image_size"]
    x = (torch.rand(1, 3, h, w, generator=g) * 255, torch.randint(0, 6, (1, 1, 256, 256), generator=g).float() / 5)
    eager = LidarFeatures(net.backbone).eval()
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        frozen = torch.jit.optimize_for_inference(torch.jit.freeze(torch.jit.trace(eager, x, check_trace=False)))
        want = eager(*x)
        err = ((frozen(*x) - want).abs().max() / want.abs().max()).item()
    print(f"{cpu_label()}, torch {torch.__version__}, {a.preset} backbone, {a.threads} threads; frozen vs eager relative error {err:.1e}")
    rows = []
    print("| round | eager ms | frozen TorchScript ms |\n|---|---|---|")
    for r in range(a.rounds):
        rows.append({"eager_ms": median_ms(eager, x, a.runs), "frozen_ms": median_ms(frozen, x, a.runs)})
        print(f"| {r} | {rows[-1]['eager_ms']:.1f} | {rows[-1]['frozen_ms']:.1f} |", flush=True)
    e, f = statistics.median(r["eager_ms"] for r in rows), statistics.median(r["frozen_ms"] for r in rows)
    print(f"median of round medians: eager {e:.1f} ms, frozen {f:.1f} ms, ratio {f / e:.3f}")
    if a.json:
        a.json.write_text(json.dumps({"cpu": cpu_label(), "torch": torch.__version__, "preset": a.preset, "threads": a.threads, "relative_error": err,
                                      "rounds": rows, "eager_median_ms": e, "frozen_median_ms": f, "ratio": f / e}, indent=2) + "\n")


if __name__ == "__main__":
    main()
