#!/usr/bin/env python3
"""What a DAgger collection (`endfuser sim collect --policy model`) taught: for every trainable frame, the expert's
2 s rollout label (`expert_waypoints`) against the future the model actually drove (TF++'s label, from the ego
matrices), both in the CARLA ego frame. Prints the share of frames whose rollout was not clean (dropped by the
trainer), how far the last waypoints are apart, and where the expert stops while the model drove on.
Usage: tools/dagger_labels.py DATA_DIR [summary.json]"""
import gzip
import json
import sys
from pathlib import Path

import numpy as np

from cli import positional

SKIP_FIRST, PRED_LEN = 10, 8  # the sample range (src/dataset/mod.rs)
argv = positional(__doc__, 1, 2)
root = Path(argv[0])
rows, dropped, routes = [], 0, 0
for res in sorted(root.rglob("results.json.gz")):
    d = res.parent
    if json.load(gzip.open(res))["meta"].get("labels") != "expert_rollout":
        continue
    routes += 1
    ms = [json.load(gzip.open(f)) for f in sorted((d / "measurements").glob("*.json.gz"))]
    for i in range(SKIP_FIRST, len(ms) - PRED_LEN - 1):
        e = ms[i]["expert_waypoints"]
        if e is None:
            dropped += 1
            continue
        inv = np.linalg.inv(np.array(ms[i]["ego_matrix"]))
        driven = np.array([(inv @ np.array(ms[i + 1 + k]["ego_matrix"]) @ [0, 0, 0, 1.0])[:2] for k in range(PRED_LEN)])
        rows.append((np.array(e)[-1], driven[-1]))
if not rows:
    sys.exit(f"{root}: no route with expert rollout labels (collect with --policy model)")
e, d = np.array([r[0] for r in rows]), np.array([r[1] for r in rows])
gap = np.linalg.norm(e - d, axis=1)
stop_e, stop_d = np.linalg.norm(e, axis=1) < 1.0, np.linalg.norm(d, axis=1) < 1.0
out = {
    "routes": routes,
    "frames": len(rows) + dropped,
    "dropped_unclean_rollout_percent": 100 * dropped / (len(rows) + dropped),
    "last_waypoint_gap_m": {"median": float(np.median(gap)), "mean": float(gap.mean()), "over_0.5_percent": float(100 * (gap > 0.5).mean()), "over_2_percent": float(100 * (gap > 2).mean())},
    "lateral_gap_over_0.5_percent": float(100 * (np.abs(e[:, 1] - d[:, 1]) > 0.5).mean()),
    "expert_stops": int(stop_e.sum()),
    "model_stopped": int(stop_d.sum()),
    "expert_stops_model_drove_on": int((stop_e & ~stop_d).sum()),
    "model_stopped_expert_drives": int((stop_d & ~stop_e).sum()),
}
g = out["last_waypoint_gap_m"]
print(f"{routes} routes, {out['frames']} frames, {out['dropped_unclean_rollout_percent']:.1f} % dropped (the rollout hit something or left the route)")
print(f"expert vs driven 8th waypoint: median {g['median']:.2f} m, mean {g['mean']:.2f} m, > 0.5 m {g['over_0.5_percent']:.1f} %, > 2 m {g['over_2_percent']:.1f} %; lateral > 0.5 m {out['lateral_gap_over_0.5_percent']:.1f} %")
print(f"stops (8th waypoint < 1 m): expert {out['expert_stops']}, model {out['model_stopped']}; the expert stops where the model drove on: {out['expert_stops_model_drove_on']}, the reverse: {out['model_stopped_expert_drives']}")
if len(argv) > 1:
    Path(argv[1]).write_text(json.dumps(out, indent=2))
