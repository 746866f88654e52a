"""PyTorch-eager reference timing of the tfpp backbone (timm regnety_032 ×2 + TF++ fusion GPTs), for the side-by-side
comparison with `endfuser bench --init-random tfpp`. Same inputs (1×3×256×1024 image, 1×1×256×256 BEV).

    .venv/bin/python benches/tfpp_backbone_pytorch.py [--threads 2] [--runs 10]
"""
import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from endfuser_torch import model as ref  # noqa: E402
import yaml  # noqa: E402
import subprocess  # noqa: E402

ap = argparse.ArgumentParser()
ap.add_argument("--threads", type=int, default=2)
ap.add_argument("--runs", type=int, default=10)
ap.add_argument("--warmup", type=int, default=3)
a = ap.parse_args()
torch.set_num_threads(a.threads)
root = Path(__file__).resolve().parents[1]
cfg = yaml.safe_load(subprocess.run([str(root / "target/release/endfuser"), "config", "tfpp"], capture_output=True, text=True, check=True).stdout)
bb = ref.Backbone(cfg, use_timm=True).eval()
img = torch.rand(1, 3, 256, 1024) * 255
lid = torch.rand(1, 1, 256, 256)
with torch.inference_mode():
    for _ in range(a.warmup):
        bb(img, lid)
    t = []
    for _ in range(a.runs):
        t0 = time.perf_counter()
        bb(img, lid)
        t.append((time.perf_counter() - t0) * 1e3)
t.sort()
print(f"PyTorch {torch.__version__} eager tfpp backbone, {a.threads} threads, {a.runs} runs: "
      f"median {statistics.median(t):.1f} ms, min {t[0]:.1f} ms, p90 {t[int(0.9 * (len(t) - 1))]:.1f} ms")
