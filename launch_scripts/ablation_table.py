#!/usr/bin/env python3
"""Table 1 of the paper for our evaluation JSONs: DS, RC, IS and per-km infractions as mean ± std over the
repetitions (rows: no rule, λ = 0.3, λ = 0.4, naïve speed reduction). Usage: ablation_table.py out.md"""
import json
import sys
from pathlib import Path

ROWS = [("EnDfuser lite, no rule", "results/eval_lite.json"), ("+ safety rule λ = 0.3", "results/eval_lite_lambda0.3.json"),
        ("+ safety rule λ = 0.4", "results/eval_lite_lambda0.4.json"), ("+ naïve −1 km/h", "results/eval_lite_naive1kmh.json"),
        ("expert (privileged)", "results/eval_expert.json")]
PER_KM = ["collisions_pedestrian", "collisions_vehicle", "collisions_static", "red_light", "stop_sign", "timeouts", "blocked"]


def cell(v, std=None, d=2):
    if isinstance(v, dict):
        v, std = v["mean"], v["std"]
    return f"{v:.{d}f}" + (f" ± {std:.{d}f}" if std is not None else "")


lines = ["| agent | reps | DS ↑ | RC ↑ | IS ↑ | ped/km | veh/km | stat/km | red/km | stop/km | timeout/km | blocked/km |",
         "|---|---|---|---|---|---|---|---|---|---|---|---|"]
for name, path in ROWS:
    p = Path(path)
    if not p.exists():
        continue
    r = json.loads(p.read_text())
    reps = r.get("repetitions", 1)
    std = lambda k: r.get(f"{k}_std") if reps > 1 else None  # noqa: E731
    lines.append(f"| {name} | {reps} | {cell(r['driving_score'], std('driving_score'), 1)} | {cell(r['route_completion'], std('route_completion'), 1)} | "
                 f"{cell(r['infraction_score'], std('infraction_score'), 3)} | " + " | ".join(cell(r["per_km"][k]) for k in PER_KM) + " |")
Path(sys.argv[1]).write_text("\n".join(lines) + "\n")
print("\n".join(lines))
