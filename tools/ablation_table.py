#!/usr/bin/env python3
"""Table 1 of the paper for our evaluation JSONs: DS, RC, IS, the outside-lanes share and per-km infractions as
mean ± std over the repetitions (rows: no rule, λ = 0.3, λ = 0.4, naïve speed reduction, then the privileged
references). A row pools every repetition it finds: the repetitions inside `results/eval_lite.json` (`sim eval
--reps N`) and those of `results/eval_lite_seed<S>.json` files added later (`SEED=S launch_scripts/eval_ablation.sh 1 none`).
Writes the Markdown table and the pooled numbers as JSON next to it.
Usage: tools/ablation_table.py out.md"""
import json
import statistics
from pathlib import Path

from cli import positional

ROWS = [("EnDfuser lite, no rule", "results/eval_lite.json"), ("+ safety rule λ = 0.3", "results/eval_lite_lambda0.3.json"),
        ("+ safety rule λ = 0.4", "results/eval_lite_lambda0.4.json"), ("+ naïve −1 km/h", "results/eval_lite_naive1kmh.json"),
        ("no rule, medoid candidate instead of a random one", "results/eval_lite_medoid.json"),
        ("waypoint oracle through the model's PID (privileged)", "results/eval_oracle.json"),
        ("expert (privileged)", "results/eval_expert.json")]
PER_KM = ["collisions_pedestrian", "collisions_vehicle", "collisions_static", "red_light", "stop_sign", "route_deviations", "timeouts", "blocked"]


def repetitions(path):
    """Every repetition's aggregate in this file and in its `_seed<S>` siblings, with the wall time per repetition."""
    base = Path(path)
    files = [base] + sorted(base.parent.glob(f"{base.stem}_seed*.json"))
    reps = []
    for f in files:
        if not f.exists():
            continue
        r = json.loads(f.read_text())
        inner = r.get("per_repetition", [r])
        for rep in inner:
            rep = dict(rep)
            rep["wall_min"] = r.get("wall_s", float("nan")) / 60 / len(inner)
            reps.append(rep)
    return reps


def stats(values):
    m = statistics.fmean(values)
    return {"mean": m, "std": statistics.stdev(values) if len(values) > 1 else None}


def cell(s, d=2):
    return f"{s['mean']:.{d}f}" + (f" ± {s['std']:.{d}f}" if s["std"] is not None else "")


def main(out):
    header = ["agent", "reps", "DS ↑", "RC ↑", "IS ↑", "outside lanes %", "ped/km", "veh/km", "stat/km", "red/km", "stop/km", "dev/km", "timeout/km",
              "blocked/km", "min per rep"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    pooled = {}
    for name, path in ROWS:
        reps = repetitions(path)
        if not reps:
            continue
        row = {k: stats([r[k] for r in reps]) for k in ["driving_score", "route_completion", "infraction_score"]}
        row["outside_lanes_percent"] = stats([r.get("outside_lanes_percent", 0.0) for r in reps])
        row["per_km"] = {k: stats([r["per_km"].get(k, 0.0) for r in reps]) for k in PER_KM}
        row["wall_min"] = stats([r["wall_min"] for r in reps])
        row["repetitions"] = len(reps)
        pooled[name] = row
        cells = [name, str(len(reps)), cell(row["driving_score"], 1), cell(row["route_completion"], 1), cell(row["infraction_score"], 3),
                 cell(row["outside_lanes_percent"], 1)] + [cell(row["per_km"][k]) for k in PER_KM] + [cell(row["wall_min"], 1)]
        lines.append("| " + " | ".join(cells) + " |")
    Path(out).write_text("\n".join(lines) + "\n")
    Path(out).with_suffix(".json").write_text(json.dumps(pooled, indent=2))
    print("\n".join(lines))


if __name__ == "__main__":
    main(positional(__doc__, 1, 1)[0])
