"""tools/scoreboard.py: which runs count against the closed-loop checks, and their pooling (worked out by hand)."""
import json

import pytest

import scoreboard


def run(ds, **kw):
    r = {"agent": "model", "lambda": None, "set": "test", "naive_kmh": 0.0, "selection": "random",
         "speed_from": "selected", "brake_speed": 0.4, "route_targets": "uniform", "driving_score": ds,
         "route_completion": 2 * ds, "infraction_score": ds / 100, "noise": {"hide_light_heads": True}}
    r.update(kw)
    return r


def test_filters_and_pools(tmp_path):
    exp = tmp_path / "experiments"
    exp.mkdir()
    files = {
        "m_eval_seed0": run(30.0), "m_eval_seed1": run(34.0),
        "m_eval_seed2": run(90.0, **{"lambda": 0.3}),  # the safety rule on: not the check
        "m_eval_seed3": run(90.0, naive_kmh=1.0),  # the naive slow-down
        "m_eval_seed4": run(90.0, set="dev"),  # not the held-out routes
        "m_eval_seed5": run(90.0, selection="medoid"),
        "m_eval_steps8_seed0": run(90.0),  # another stem that only starts the same
        "d_eval": run(20.0, noise={}),  # written before --hide-light-heads existed
    }
    for name, r in files.items():
        (exp / f"{name}.json").write_text(json.dumps(r))
    (exp / "m_eval_seed1_uncertainty_summary.json").write_text(
        json.dumps({"ratio_junction_or_interaction_to_straight": 0.7}))
    rows = scoreboard.collect(tmp_path, [("m_eval", 29, "m"), ("d_eval", 12, "d"), ("absent", 1, "x")])
    assert [r["stem"] for r in rows] == ["m_eval", "d_eval"]
    m, d = rows
    assert m["ds"] == [30.0, 34.0] and m["rc"] == [60.0, 68.0] and m["ratios"] == [0.7]
    assert m["world"] == "lamps hidden" and d["world"] == "no lamps"
    # Sample std of 30 and 34: sqrt(((30-32)² + (34-32)²) / 1) = 2.83.
    assert scoreboard.mean_std(m["ds"]) == "32.00 ± 2.83"
    assert scoreboard.mean_std([20.0]) == "20.00"


def test_mixed_worlds_refused(tmp_path):
    (tmp_path / "w.json").write_text(json.dumps(run(10.0)))
    (tmp_path / "w_seed1.json").write_text(json.dumps(run(12.0, noise={"hide_light_heads": False})))
    with pytest.raises(ValueError, match="different worlds"):
        scoreboard.collect(tmp_path, [("w", 30, "w")])
