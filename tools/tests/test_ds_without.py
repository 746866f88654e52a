"""tools/ds_without.py against driving scores worked out by hand (CARLA's penalties)."""
import json

import pytest

import ds_without


def route(rc, vehicle=0, static=0, red=0, pedestrian=0, stop=0, outside=0.0):
    return {"route_completion": rc, "collisions_vehicle": vehicle, "collisions_static": static, "red_lights": red,
            "collisions_pedestrian": pedestrian, "stop_signs": stop, "outside_lanes_percent": outside}


def test_by_hand():
    # 50 % RC, one vehicle collision, one red light, 10 % outside the lanes: 50 · 0.6 · 0.7 · 0.9 = 18.9.
    a = route(50.0, vehicle=1, red=1, outside=10.0)
    # A full route with two static hits and a pedestrian: 100 · 0.65² · 0.5 = 21.125.
    b = route(100.0, static=2, pedestrian=1)
    assert ds_without.route_ds(a) == pytest.approx(18.9)
    assert ds_without.route_ds(b) == pytest.approx(21.125)
    assert ds_without.route_ds(a, ("collisions_vehicle",)) == pytest.approx(31.5)
    assert ds_without.route_ds(a, ("collisions_vehicle", "red_lights", ds_without.OUTSIDE)) == pytest.approx(50.0)
    assert ds_without.mean_ds([a, b], ("collisions_static",)) == pytest.approx((18.9 + 50.0) / 2)


def test_table_and_mismatch(tmp_path, capsys):
    routes = [route(50.0, vehicle=1, red=1, outside=10.0), route(100.0)]
    (tmp_path / "ok.json").write_text(json.dumps({"driving_score": (18.9 + 100.0) / 2, "per_route": routes}))
    ds_without.main([str(tmp_path / "ok")])
    row = capsys.readouterr().out.splitlines()[2].split(" | ")
    assert row[1] == "59.45" and row[2] == "65.75"  # DS; without vehicle: (31.5 + 100) / 2
    (tmp_path / "bad.json").write_text(json.dumps({"driving_score": 70.0, "per_route": routes}))
    with pytest.raises(SystemExit, match="recomputed DS 59.4500 but the run reports 70.0000"):
        ds_without.main([str(tmp_path / "bad")])
