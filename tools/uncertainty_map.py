#!/usr/bin/env python3
"""Uncertainty maps like the paper's town maps: each inference frame's σ²_s at the ego position, downsampled to
2 Hz, colour coded from 0 (white) to 0.6 (burgundy), over the town maps `sim eval --uncertainty-log` writes.
Also compares σ²_s on junction / interaction frames with straight-road frames (neither), overall and within ego-speed
bins, printed and saved as JSON.
Usage: tools/uncertainty_map.py uncertainty.csv out.png [summary.json]"""
import csv
import json
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import LinearSegmentedColormap  # noqa: E402

from cli import positional  # noqa: E402

argv = positional(__doc__, 2, 3)
log = Path(argv[0])
rows = list(csv.DictReader(open(log)))
for r in rows:
    for k in ("t", "x", "y", "speed", "sigma2_s", "sigma2_yaw"):
        r[k] = float(r[k])
    for k in ("safety_brake", "junction", "interaction"):
        r[k] = r[k] == "true"
    r["town"] = int(r["route"].split("_")[0].removeprefix("town"))

cmap = LinearSegmentedColormap.from_list("unc", ["#ffffff", "#f4a582", "#b2182b", "#800020"])
towns = sorted({r["town"] for r in rows})
cols = min(2, len(towns))
fig, axes = plt.subplots((len(towns) + cols - 1) // cols, cols, figsize=(7 * cols, 6.5 * ((len(towns) + cols - 1) // cols)), squeeze=False)
for ax, town in zip(axes.flat, towns):
    named = lambda ext: log.with_name(f"{log.stem}_town{town}.{ext}")  # not with_suffix: the stem may hold a dot
    meta = json.loads(named("json").read_text())
    ax.imshow(plt.imread(named("png")))
    # 2 Hz: the first frame of every half second of each route.
    seen, pts = set(), []
    for r in rows:
        if r["town"] != town:
            continue
        key = (r["route"], int(r["t"] * 2))
        if key not in seen:
            seen.add(key)
            pts.append(((r["x"] - meta["x0"]) / meta["m_per_px"], (meta["y1"] - r["y"]) / meta["m_per_px"], r["sigma2_s"]))
    pts.sort(key=lambda p: p[2])  # high variance on top
    p = np.array(pts)
    sc = ax.scatter(p[:, 0], p[:, 1], c=p[:, 2], cmap=cmap, vmin=0.0, vmax=0.6, s=14, edgecolors="k", linewidths=0.2)
    ax.set_title(f"town {town}: σ²_s along the evaluation routes (2 Hz)")
    ax.axis("off")
for ax in list(axes.flat)[len(towns):]:
    ax.axis("off")
fig.colorbar(sc, ax=axes.ravel().tolist(), shrink=0.6, label="σ²_s  (m/s)²")
fig.savefig(argv[1], dpi=100, bbox_inches="tight")

groups = defaultdict(list)
for r in rows:
    groups["junction"].append(r["sigma2_s"]) if r["junction"] else None
    groups["interaction"].append(r["sigma2_s"]) if r["interaction"] else None
    groups["junction_or_interaction"].append(r["sigma2_s"]) if (r["junction"] or r["interaction"]) else groups["straight"].append(r["sigma2_s"])
summary = {k: {"frames": len(v), "mean": float(np.mean(v)) if v else None, "median": float(np.median(v)) if v else None} for k, v in groups.items()}
s, j = summary["straight"]["mean"], summary["junction_or_interaction"]["mean"]
summary["ratio_junction_or_interaction_to_straight"] = (j / s) if s and j is not None else None
# σ²_s grows with speed and straight road is driven faster, so the same comparison within ego-speed bins (m/s).
by_speed = {}
for lo, hi in [(0, 1), (1, 3), (3, 5), (5, 99)]:
    inb = [r for r in rows if lo <= r["speed"] < hi]
    ji = [r["sigma2_s"] for r in inb if r["junction"] or r["interaction"]]
    st = [r["sigma2_s"] for r in inb if not (r["junction"] or r["interaction"])]
    by_speed[f"{lo}-{hi}"] = {"junction_or_interaction": {"frames": len(ji), "mean": float(np.mean(ji)) if ji else None}, "straight": {"frames": len(st), "mean": float(np.mean(st)) if st else None}, "ratio": float(np.mean(ji) / np.mean(st)) if ji and st and np.mean(st) > 0 else None}
summary["by_ego_speed"] = by_speed
print(json.dumps(summary, indent=2))
if len(argv) > 2:
    Path(argv[2]).write_text(json.dumps(summary, indent=2))
print(f"wrote {argv[1]}")
