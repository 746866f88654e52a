"""tools/sigma_before_collisions.py on a hand-made evaluation: the aligned means, the speed-matched expectation and
the merging of repeated contacts are the hand-computed ones."""
import json
import subprocess
import sys
from pathlib import Path

import sigma_before_collisions as S

ROOT = Path(__file__).resolve().parents[2]


def rows(route, n, speed, sigma):
    return [{"route": route, "t": f"{i * 0.1:.2f}", "speed": str(speed(i * 0.1)), "sigma2_s": str(sigma(i * 0.1))} for i in range(n)]


def test_by_hand(tmp_path):
    # Route a: 4 m/s throughout, σ²_s 0.1, but 0.5 in the second before its collision at 10 s (a repeat at 12 s is
    # the same contact). Route b: 0.5 m/s, σ²_s 0.02, a collision at 3 s (less than 5 s of log: left out).
    a = rows("a", 150, lambda t: 4.0, lambda t: 0.5 if 9.0 <= t < 10.0 else 0.1)
    b = rows("b", 60, lambda t: 0.5, lambda t: 0.02)
    results = {"per_route": [
        {"name": "a", "infractions": ["CollisionVehicle at 10.0 s", "CollisionVehicle at 12.0 s", "OutsideRouteLanes 1.0 % of 10 m"]},
        {"name": "b", "infractions": ["CollisionStatic at 3.0 s"]},
    ]}
    res = S.analyse(results, a + b)
    assert res["collisions"] == 1 and res["by_kind"]["CollisionVehicle"] == 1
    assert res["skipped"] == [{"route": "b", "t": 3.0, "kind": "CollisionStatic"}]
    obs, exp, off = res["observed_mean"], res["expected_mean"], res["offsets_s"]
    # Bins of 0.5 s from −5 s: bins centred at −0.75 and −0.25 hold the 0.5 frames, the others 0.1.
    for o, v in zip(off, obs):
        want = 0.5 if -1.0 < o < 0.0 else 0.1
        assert abs(v - want) < 1e-12, (o, v)
    # Expected: every frame of route a is in the 3–5 m/s band, whose mean is (140·0.1 + 10·0.5) / 150.
    band = (140 * 0.1 + 10 * 0.5) / 150
    assert all(abs(e - band) < 1e-12 for e in exp)
    assert abs(res["speed_band_mean_sigma2_s"]["band0"] - 0.02) < 1e-12
    # The last second against −5…−3 s: 0.5 / 0.1.
    assert abs(res["last_second_over_first_two"]["observed"][0] - 5.0) < 1e-9
    assert abs(res["last_second_over_first_two"]["expected"][0] - 1.0) < 1e-9


def test_cli_writes_table_json_and_png(tmp_path):
    a = rows("a", 150, lambda t: 4.0, lambda t: 0.1)
    (tmp_path / "r.json").write_text(json.dumps({"per_route": [{"name": "a", "infractions": ["CollisionPedestrian at 8.0 s"]}]}))
    (tmp_path / "u.csv").write_text("route,t,speed,sigma2_s\n" + "".join(f"{r['route']},{r['t']},{r['speed']},{r['sigma2_s']}\n" for r in a))
    subprocess.run([sys.executable, str(ROOT / "tools" / "sigma_before_collisions.py"), tmp_path / "r.json", tmp_path / "u.csv", tmp_path / "out"],
                   check=True, capture_output=True)
    assert (tmp_path / "out.png").stat().st_size > 1000
    assert "1 collisions (vehicle 0, pedestrian 1, static 0" in (tmp_path / "out.md").read_text()
    assert json.loads((tmp_path / "out.json").read_text())["collisions"] == 1
