"""The tfpp backbone, ours against PyTorch eager, side by side in one run: rounds alternate between PyTorch (timm
regnety_032 ×2 + TF++ fusion, in this process) and `endfuser bench --init-random tfpp --only 2,1` (the backbone
with a negligible decoder), the same inputs (1×3×256×1024 image, 1×1×256×256 BEV) and threads. Prints the CPU, a
table of per-round medians and the ratio of the medians over all runs.

    .venv/bin/python benches/tfpp_side_by_side.py [--threads 2] [--rounds 4] [--runs 5] [--json results/tfpp_side_by_side_cpu.json]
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

BIN = ROOT / "target" / "release" / "endfuser"


def cpu():
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            name = line.split(":", 1)[1].strip()
        if line.startswith("flags"):
            flags = set(line.split(":", 1)[1].split())
            return name, sorted(flags & {"avx2", "fma", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile"})
    return "unknown", []


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--runs", type=int, default=5, help="timed forwards per side and round")
    ap.add_argument("--bin", type=Path, action="append", help="endfuser builds to time (default: target/release/endfuser); "
                    "several give a before/after in the same run")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    cfg = yaml.safe_load(subprocess.run([str(BIN), "config", "tfpp"], capture_output=True, text=True, check=True).stdout)
    bb = ref.Backbone(cfg, use_timm=True).eval()
    img, lid = torch.rand(1, 3, 256, 1024) * 255, torch.rand(1, 1, 256, 256)
    name, flags = cpu()
    print(f"CPU: {name} ({' '.join(flags)}), {a.threads} threads, torch {torch.__version__}")
    bins = a.bin or [BIN]
    rows, torch_all, ours_all = [], [], {str(b): [] for b in bins}
    with torch.inference_mode():
        for _ in range(2):
            bb(img, lid)
        for r in range(a.rounds):
            ts = []
            for _ in range(a.runs):
                t = time.perf_counter()
                bb(img, lid)
                ts.append(1e3 * (time.perf_counter() - t))
            tm = statistics.median(ts)
            torch_all += ts
            row = {"round": r, "pytorch_ms": tm}
            for b in bins:
                with tempfile.NamedTemporaryFile(suffix=".json") as f:
                    subprocess.run([str(b), "bench", "--init-random", "tfpp", "--threads", str(a.threads), "--only", "2,1", "--runs", str(a.runs),
                                    "--warmup", "2", "--json", f.name], capture_output=True, text=True, check=True)
                    ob = json.loads(Path(f.name).read_text())["rows"][0]["stage_median_ms"]["backbone"]
                row[str(b)] = ob
                ours_all[str(b)].append(ob)
            rows.append(row)
            print(f"round {r}: PyTorch eager {tm:8.1f} ms | " + " | ".join(f"{b} {row[str(b)]:8.1f} ms ({row[str(b)] / tm:.3f})" for b in bins))
    tm = statistics.median(torch_all)
    om = {b: statistics.median(v) for b, v in ours_all.items()}
    print("\n| backbone | median ms | ÷ PyTorch |\n|---|---|---|")
    print(f"| PyTorch eager | {tm:.1f} | 1 |")
    for b, v in om.items():
        print(f"| {b} | {v:.1f} | {v / tm:.3f} |")
    if a.json:
        a.json.write_text(json.dumps({"cpu": name, "flags": flags, "threads": a.threads, "torch": torch.__version__, "rounds": rows,
                                      "pytorch_median_ms": tm, "ours_median_ms": om, "ratio": {b: v / tm for b, v in om.items()}}, indent=1))

if __name__ == "__main__":
    main()
