"""Ours against PyTorch eager, side by side in one run: rounds alternate between PyTorch (the reference model of
endfuser_torch, in this process) and `endfuser bench --init-random PRESET`, the same input sizes, untrained weights
on both sides and the same number of cores. Prints the CPU, a table of per-round medians and the ratio of the medians
over all runs.

- `--preset tfpp` (default): the backbone only (timm regnety_032 ×2 + TF++ fusion, 1×3×256×1024 image, 1×1×256×256
  BEV) against `bench --only 2,1`'s backbone stage.
- `--preset lite`: the backbone, and the decoder (memory tokens + 2 DDIM steps over N = 128 candidates), against
  `bench --only 2,128`'s backbone and decoder stages.

    .venv/bin/python benches/side_by_side.py [--preset tfpp] [--threads 2] [--rounds 4] [--runs 5] [--json results/side_by_side_tfpp_cpu.json]
    .venv/bin/python benches/side_by_side.py --preset lite --variant "--threads 2" --variant "--threads 1 --parallel"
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
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from endfuser_torch import model as ref  # noqa: E402

sys.path.insert(0, str(ROOT / "tools"))
from machine import cpu  # noqa: E402

BIN = ROOT / "target" / "release" / "endfuser"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", choices=["tfpp", "lite"], default="tfpp")
    ap.add_argument("--threads", type=int, default=2, help="PyTorch's intra-op threads (and ours without --variant)")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--runs", type=int, default=5, help="timed forwards per side and round")
    ap.add_argument("--bin", type=Path, action="append", help="endfuser builds to time (default: target/release/endfuser); "
                    "several give a before/after in the same run")
    ap.add_argument("--variant", action="append", help="`endfuser bench` arguments to time target/release/endfuser with "
                    "(default: --threads THREADS); several give each a column")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    cfg = yaml.safe_load(subprocess.run([str(BIN), "config", a.preset], capture_output=True, text=True, check=True).stdout)
    tfpp = a.preset == "tfpp"
    net = ref.EnDfuserRef(cfg, use_timm=tfpp).eval()
    h, w = cfg["backbone"]["image_size"]
    img, lid = torch.rand(1, 3, h, w) * 255, torch.rand(1, 1, 256, 256)
    tp, speed = torch.tensor([[12.0, -3.0]]), torch.tensor([[4.0]])
    noise = torch.randn(128, 8, 2)
    # stage → a callable timing it; the decoder's input is the backbone's output of the warm-up
    stages = {"backbone": lambda: net.backbone(img, lid)}
    row_only = "2,1" if tfpp else "2,128"
    if not tfpp:
        feats = None

        def decoder():
            mem = net.memory(feats, tp, speed)
            return ref.ddim(net, mem, noise, 2)
        stages["decoder"] = decoder
    name, flags = cpu()
    print(f"CPU: {name} ({' '.join(flags)}), {a.threads} threads, torch {torch.__version__}")
    # (label, binary, threads and other bench arguments)
    if a.variant:
        bins = [(v, BIN, v.split()) for v in a.variant]
    else:
        bins = [(str(b), b, ["--threads", str(a.threads)]) for b in (a.bin or [BIN])]
    rows = []
    torch_all = {st: [] for st in stages}
    ours_all = {(label, st): [] for label, _, _ in bins for st in stages}
    with torch.inference_mode():
        for _ in range(2):
            feats = net.backbone(img, lid)["lidar_features"]
            for f in stages.values():
                f()
        for r in range(a.rounds):
            row = {"round": r}
            for st, f in stages.items():
                ts = []
                for _ in range(a.runs):
                    t = time.perf_counter()
                    f()
                    ts.append(1e3 * (time.perf_counter() - t))
                torch_all[st] += ts
                row[f"pytorch {st}"] = statistics.median(ts)
            for label, b, args in bins:
                with tempfile.NamedTemporaryFile(suffix=".json") as f:
                    subprocess.run([str(b), "bench", "--init-random", a.preset, *args, "--only", row_only, "--runs", str(a.runs),
                                    "--warmup", "2", "--json", f.name], capture_output=True, text=True, check=True)
                    med = json.loads(Path(f.name).read_text())["rows"][0]["stage_median_ms"]
                for st in stages:
                    row[f"{label} {st}"] = med[st]
                    ours_all[(label, st)].append(med[st])
            rows.append(row)
            print(f"round {r}: " + " | ".join(f"{k} {v:.1f} ms" for k, v in row.items() if k != "round"))
    tm = {st: statistics.median(v) for st, v in torch_all.items()}
    om = {k: statistics.median(v) for k, v in ours_all.items()}
    print(f"\n| {a.preset} | " + " | ".join(f"{st} median ms | ÷ PyTorch" for st in stages) + " |")
    print("|---|" + "---|---|" * len(stages))
    print("| PyTorch eager | " + " | ".join(f"{tm[st]:.1f} | 1" for st in stages) + " |")
    for label, _, _ in bins:
        print(f"| {label} | " + " | ".join(f"{om[(label, st)]:.1f} | {om[(label, st)] / tm[st]:.3f}" for st in stages) + " |")
    if a.json:
        a.json.write_text(json.dumps({"cpu": name, "flags": flags, "preset": a.preset, "threads": a.threads, "torch": torch.__version__, "rounds": rows,
                                      "pytorch_median_ms": tm, "ours_median_ms": {f"{lb} {st}": v for (lb, st), v in om.items()},
                                      "ratio": {f"{lb} {st}": v / tm[st] for (lb, st), v in om.items()}}, indent=1))

if __name__ == "__main__":
    main()
