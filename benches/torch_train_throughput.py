"""Throughput of the PyTorch trainer (endfuser_torch.train): training samples per second with 1 process and with k
processes under torchrun (gloo on CPU, nccl with --device cuda), and the peak memory of the streaming loader.

    .venv/bin/python benches/torch_train_throughput.py --data DATA [--procs 1 2] [--steps 40] [--device cpu]

Prints a table (median samples/s over the 10-step windows after the first, which holds the start-up) with the CPU
model, and writes it as JSON with --out. Every configuration has the same global batch (--batch-size) and the same
total of cores (--cores, split over the processes).
"""
import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))
from machine import cpu_label  # noqa: E402


def run(a, procs, out):
    args = ["-m", "endfuser_torch.train", "--data", *map(str, a.data), "--out", str(out), "--batch-size", str(a.batch_size),
            "--workers", str(a.workers), "--threads", str(max(1, a.cores // procs)), "--max-steps", str(a.steps), "--no-export",
            "--device", a.device, *(["--all-routes"] if a.all_routes else []), *(["--bf16"] if a.bf16 else [])]
    cmd = [sys.executable, *args] if procs == 1 else [str(Path(sys.executable).parent / "torchrun"), "--standalone", f"--nproc_per_node={procs}", *args]
    t0 = time.time()
    subprocess.run(cmd, cwd=ROOT, check=True, env={**os.environ, "GLOO_SOCKET_IFNAME": "lo"}, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    rates = [r["samples_per_s"] for r in rows if r["kind"] == "train"][1:]
    return {"procs": procs, "threads_per_proc": max(1, a.cores // procs), "samples_per_s": statistics.median(rates) if rates else None,
            "windows": len(rates), "wall_s": time.time() - t0}


def loader_memory(a):
    """Peak resident memory of the main process and of the worker processes while a DataLoader streams the set once."""
    import torch
    import yaml

    from endfuser_torch import data as D

    cfg = yaml.safe_load(subprocess.run([str(ROOT / "target" / "release" / "endfuser"), "config", "lite"], capture_output=True, text=True, check=True).stdout)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    ds = D.TfppDataset(D.find_routes(a.data, a.all_routes), cfg["backbone"]["image_size"], twins=True)
    indexed = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    n = min(len(ds), a.steps * a.batch_size)
    dl = torch.utils.data.DataLoader(torch.utils.data.Subset(ds, range(n)), batch_size=a.batch_size, num_workers=a.workers)
    t0 = time.time()
    for _ in dl:
        pass
    dt = time.time() - t0
    return {"frames_indexed": ds.frames, "samples_read": n, "main_peak_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "main_index_mib": (indexed - before) / 1024, "worker_peak_mib": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024,
            "workers": a.workers, "loader_samples_per_s": n / dt}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", nargs="+", type=Path, required=True)
    ap.add_argument("--all-routes", action="store_true")
    ap.add_argument("--procs", nargs="+", type=int, default=[1, 2])
    ap.add_argument("--cores", type=int, default=os.cpu_count())
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--bf16", action="store_true")
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    res = {"cpu": cpu_label(), "device": a.device, "batch_size": a.batch_size, "steps": a.steps, "loader": loader_memory(a), "runs": []}
    with tempfile.TemporaryDirectory() as tmp:
        for p in a.procs:
            res["runs"].append(run(a, p, Path(tmp) / f"p{p}"))
    print(f"CPU: {res['cpu']}; device {a.device}; global batch {a.batch_size}; {a.steps} steps; {a.workers} loader workers per process")
    print("| processes | threads each | samples/s (median of 10-step windows) | wall s |")
    print("|---|---|---|---|")
    for r in res["runs"]:
        sps = f"{r['samples_per_s']:.2f}" if r["samples_per_s"] else "n/a"
        print(f"| {r['procs']} | {r['threads_per_proc']} | {sps} | {r['wall_s']:.0f} |")
    m = res["loader"]
    print(f"loader: {m['frames_indexed']} frames indexed (+{m['main_index_mib']:.0f} MiB in the main process), {m['samples_read']} samples "
          f"streamed at {m['loader_samples_per_s']:.1f}/s by {m['workers']} workers; peak RSS main {m['main_peak_mib']:.0f} MiB, "
          f"largest worker {m['worker_peak_mib']:.0f} MiB")
    if a.out:
        a.out.write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
