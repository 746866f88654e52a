"""How far an optimisation that changes rounding moves the planner's output: two `endfuser` binaries (a reference
build and a candidate build) plan the same dataset frames with the same weights and the same DDIM noise, and the
candidates and σ²_s (Algorithm 1: the sample variance of the candidates' speeds ‖wp₁ − wp₃‖ · 2) are compared. As
the scale of what matters, the same reference binary also plans every frame with a second noise seed: rounding must
move σ²_s far less than resampling the candidates does.

    python tools/rounding_check.py --ref OLD_BIN --new target/release/endfuser --weights weights/lite.safetensors \
        --routes DATASET_OR_ROUTE_DIR [--frames 48] [--out results/rounding_check_lite.json]
"""
import argparse
import json
import os
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from tqdm import tqdm

from machine import cpu_label


def run(binary, *args):
    r = subprocess.run([str(binary), *map(str, args)], capture_output=True, text=True, env={**os.environ, "RUST_LOG": "warn"})
    if r.returncode != 0:
        raise SystemExit(f"{binary} {' '.join(map(str, args))} failed:\n{r.stderr}")
    return r.stdout


def sigma2_s(cands):
    """σ²_s of (N, 8, 2) candidates (metres): unbiased variance of ‖wp₁ − wp₃‖ · 2."""
    speeds = np.linalg.norm(cands[:, 1] - cands[:, 3], axis=1) * 2.0
    return float(np.var(speeds, ddof=1))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ref", required=True, help="the reference build of endfuser")
    ap.add_argument("--new", required=True, help="the build with the optimisation")
    ap.add_argument("--weights", required=True)
    ap.add_argument("--routes", required=True, nargs="+", help="dataset roots or route folders (endfuser samples)")
    ap.add_argument("--frames", type=int, default=48, help="frames, evenly spaced over the samples")
    ap.add_argument("--candidates", type=int, default=128)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        run(a.new, "samples", "--out", tmp / "samples.safetensors", *a.routes)
        s = load_file(tmp / "samples.safetensors")
        n = s["image"].shape[0]
        idx = np.linspace(0, n - 1, min(a.frames, n)).round().astype(int)
        rows = []
        for i in tqdm(idx, desc="frames"):
            frame = {"image": s["image"][i : i + 1].float(), "lidar": s["lidar"][i : i + 1], "target_point": s["target_point"][i : i + 1],
                     "speed": s["speed"][i : i + 1]}
            out = {}
            for tag, binary, noise_seed in [("ref", a.ref, 0), ("new", a.new, 0), ("resampled", a.ref, 1)]:
                noise = torch.randn(a.candidates, 8, 2, generator=torch.Generator().manual_seed(noise_seed * 1_000_003 + int(i)))
                save_file({**frame, "noise": noise}, tmp / "in.safetensors")
                run(binary, "features", "--weights", a.weights, "--threads", a.threads, "--inputs", tmp / "in.safetensors",
                    "--output", tmp / f"{tag}.safetensors")
                f = load_file(tmp / f"{tag}.safetensors")
                out[tag] = (f["candidates"].numpy(), f["memory"].numpy())
            (c_ref, m_ref), (c_new, m_new), (c_res, _) = out["ref"], out["new"], out["resampled"]
            v_ref, v_new, v_res = sigma2_s(c_ref), sigma2_s(c_new), sigma2_s(c_res)
            rows.append({"frame": int(i), "memory_rel_err": float(np.abs(m_new - m_ref).max() / np.abs(m_ref).max()),
                         "candidates_max_abs_m": float(np.abs(c_new - c_ref).max()), "bit_identical": bool(np.array_equal(c_new, c_ref)),
                         "sigma2_s_ref": v_ref, "sigma2_s_abs_change": abs(v_new - v_ref), "sigma2_s_resampling_change": abs(v_res - v_ref)})
    col = lambda k: np.array([r[k] for r in rows])  # noqa: E731
    summary = {
        "cpu": cpu_label(), "ref": str(a.ref), "new": str(a.new), "weights": a.weights, "frames": len(rows), "candidates": a.candidates,
        "bit_identical_frames": int(col("bit_identical").sum()),
        "memory_rel_err_max": float(col("memory_rel_err").max()),
        "candidates_max_abs_m": float(col("candidates_max_abs_m").max()),
        "sigma2_s_abs_change_max": float(col("sigma2_s_abs_change").max()),
        "sigma2_s_abs_change_median": float(np.median(col("sigma2_s_abs_change"))),
        "sigma2_s_resampling_change_median": float(np.median(col("sigma2_s_resampling_change"))),
        "sigma2_s_resampling_change_min": float(col("sigma2_s_resampling_change").min()),
        "sigma2_s_ref_median": float(np.median(col("sigma2_s_ref"))),
    }
    print(f"CPU: {summary['cpu']}")
    print(f"| frames | bit-identical | memory rel. err. max | candidates max |Δ| (m) | σ²_s max |Δ| | σ²_s median |Δ| | σ²_s median |Δ| from resampling |")
    print("|---|---|---|---|---|---|---|")
    print(f"| {summary['frames']} | {summary['bit_identical_frames']} | {summary['memory_rel_err_max']:.1e} | {summary['candidates_max_abs_m']:.1e} | "
          f"{summary['sigma2_s_abs_change_max']:.1e} | {summary['sigma2_s_abs_change_median']:.1e} | {summary['sigma2_s_resampling_change_median']:.1e} |")
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps({"summary": summary, "frames": rows}, indent=1))
        print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
