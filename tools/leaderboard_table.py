#!/usr/bin/env python3
"""The README's leaderboard-rules table: each agent under the old rules on `test` and under the leaderboard-1.0
rules on `test` and `long`, DS / RC / IS as mean ± sample std over the seeds (their number in brackets), and
infractions per km.

    .venv/bin/python tools/leaderboard_table.py [RESULTS_DIR]   (default results/; prints Markdown)

Reads results/eval_{expert,oracle,lite,lite_seed1}.json (old rules), results/leaderboard/*_test_oldrules_seed*.json
(the best model under the old rules) and results/leaderboard/{agent}_{set}[_seedN].json (launch_scripts/
eval_leaderboard.sh). A missing run shows as —.
"""
import json
import statistics
from pathlib import Path

from cli import positional


def load(p):
    return json.loads(p.read_text()) if p.exists() else None


def fmt(vals, nd=1):
    if not vals:
        return "—"
    if len(vals) == 1:
        return f"{vals[0]:.{nd}f}"
    return f"{statistics.mean(vals):.{nd}f} ± {statistics.stdev(vals):.{nd}f}"


def scores(files):
    runs = [r for r in map(load, files) if r]
    if not runs:
        return "— / — / —"
    cell = " / ".join(fmt([r[k] for r in runs], nd) for k, nd in (("driving_score", 1), ("route_completion", 1), ("infraction_score", 2)))
    return f"{cell} ({len(runs)})"


def per_km(files):
    runs = [r for r in map(load, files) if r]
    return " / ".join(fmt([r["per_km"][k] for r in runs], 2) for k in ("collisions_vehicle", "collisions_static", "red_light", "timeouts"))


def table(res):
    lb = res / "leaderboard"
    seeds = lambda name, s: [lb / f"{name}_{s}_seed{i}.json" for i in (0, 1)]  # noqa: E731
    rows = [
        ("expert (privileged)", [res / "eval_expert.json"], [lb / "expert_test.json"], [lb / "expert_long.json"]),
        ("waypoint oracle (privileged)", [res / "eval_oracle.json"], [lb / "oracle_test.json"], [lb / "oracle_long.json"]),
        ("EnDfuser lite, shipped", [res / "eval_lite.json", res / "eval_lite_seed1.json"], seeds("lite", "test"), seeds("lite", "long")),
        ("EnDfuser lamps_ft2, best so far", seeds("best", "test_oldrules"), seeds("best", "test"), seeds("best", "long")),
    ]
    out = ["| agent | test, old rules: DS / RC / IS (seeds) | test, leaderboard rules | long, leaderboard rules | "
           "test per km: veh / static / red / timeouts | long per km: veh / static / red / timeouts |", "|---|---|---|---|---|---|"]
    for name, old, test, long_ in rows:
        out.append(f"| {name} | {scores(old)} | {scores(test)} | {scores(long_)} | {per_km(test)} | {per_km(long_)} |")
    return "\n".join(out)


if __name__ == "__main__":
    argv = positional(__doc__, 0, 1)
    print(table(Path(argv[0]) if argv else Path(__file__).resolve().parent.parent / "results"))
