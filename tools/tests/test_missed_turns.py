"""tools/missed_turns.py's pooled table: turns counted by side and entry speed, by hand."""
import missed_turns


def test_by_entry_speed_by_hand():
    turn = lambda side, v, missed: {"side": side, "entry_speed": v, "missed": missed}
    rows = [turn("left", 1.0, True), turn("left", 2.9, False), turn("left", 3.0, True), turn("right", 5.0, False),
            turn("right", 0.2, True), turn("right", 4.0, False)]
    assert missed_turns.by_entry_speed(rows) == {("left", "slow"): [1, 1], ("left", "fast"): [0, 1],
                                                 ("right", "slow"): [0, 1], ("right", "fast"): [2, 0]}


def test_by_red_light_by_hand():
    turn = lambda side, red, missed: {"side": side, "red_before": red, "missed": missed}
    rows = [turn("left", True, True), turn("left", True, True), turn("left", False, False), turn("right", True, False)]
    assert missed_turns.by_red_light(rows) == {("left", "red light"): [0, 2], ("left", "no red light"): [1, 0],
                                               ("right", "red light"): [1, 0], ("right", "no red light"): [0, 0]}


def test_red_light_before_entry_from_a_log(tmp_path):
    """Two routes with one left turn each (target at 60° left through the junction, deviation after it): only the
    first passes a red light, 3 s before its entry, so only its turn counts as after a red light."""
    import csv, json
    head = ["route", "t", "x", "y", "speed", "sigma2_s", "sigma2_yaw", "safety_brake", "junction", "interaction",
            "situation", "tp_x", "tp_y", "plan_end_x", "plan_end_y", "steer"]
    stem = tmp_path / "run"
    with open(f"{stem}.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(head)
        for route, red_at in (("a", 7.0), ("b", None)):
            for k in range(40):
                t = 0.5 * k
                junction = 10.0 <= t <= 12.0
                situation = "red_light" if red_at is not None and abs(t - red_at) < 0.3 else ("junction" if junction else "straight")
                w.writerow([route, t, 0, 0, 1.0, 0.1, 1.0, "false", str(junction).lower(), "false", situation,
                            5.0, 8.66, 5.0, 0.0, 0.0])
    routes = [{"name": r, "infractions": ["RouteDeviation at 14.0 s"]} for r in ("a", "b")]
    json.dump({"per_route": routes}, open(f"{stem}.json", "w"))
    rows, _ = missed_turns.turns(str(stem))
    assert [(r["route"], r["side"], r["missed"], r["red_before"]) for r in rows] == [("a", "left", True, True), ("b", "left", True, False)]
