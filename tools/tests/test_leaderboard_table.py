"""tools/leaderboard_table.py: seeds pooled as mean ± sample std, missing runs as —, per-km columns (by hand)."""
import json

import leaderboard_table as lt


def run(ds, rc, is_, veh=0.0):
    return {"driving_score": ds, "route_completion": rc, "infraction_score": is_,
            "per_km": {"collisions_vehicle": veh, "collisions_static": 0.0, "red_light": 0.5, "timeouts": 1.0}}


def test_rows_pool_seeds_and_mark_missing_runs(tmp_path):
    lb = tmp_path / "leaderboard"
    lb.mkdir()
    (tmp_path / "eval_expert.json").write_text(json.dumps(run(98.0, 100.0, 0.98)))
    (lb / "expert_test.json").write_text(json.dumps(run(97.0, 100.0, 0.97, veh=0.25)))
    (lb / "lite_test_seed0.json").write_text(json.dumps(run(20.0, 50.0, 0.40, veh=3.0)))
    (lb / "lite_test_seed1.json").write_text(json.dumps(run(30.0, 60.0, 0.50, veh=4.0)))
    rows = {line.split(" | ")[0].strip("| "): line for line in lt.table(tmp_path).splitlines()[2:]}
    # mean ± sample std of (20, 30) = 25.0 ± 7.1; of (0.40, 0.50) = 0.45 ± 0.07; (3, 4) per km → 3.50 ± 0.71.
    assert "25.0 ± 7.1 / 55.0 ± 7.1 / 0.45 ± 0.07 (2)" in rows["EnDfuser lite, shipped"]
    assert "3.50 ± 0.71 / 0.00 ± 0.00 / 0.50 ± 0.00 / 1.00 ± 0.00" in rows["EnDfuser lite, shipped"]
    assert rows["expert (privileged)"].startswith("| expert (privileged) | 98.0 / 100.0 / 0.98 (1) | 97.0 / 100.0 / 0.97 (1) | — / — / — | 0.25 /")
    assert "— / — / —" in rows["waypoint oracle (privileged)"]
