"""tools/standing_causes.py on a log written by hand."""
import csv

import standing_causes as S

HEADER = ["route", "t", "speed", "situation", "desired_speed", "creep"]


def test_free_standing_frames_by_cause(tmp_path):
    rows = [
        # route a: 0.5 s held (drives 2 m/s but stands), 1.0 s planned, 0.5 s backing off, then a red light and a
        # moving frame that count for nothing.
        ("a", 0.0, 0.0, "straight", 2.0, "none"),
        ("a", 0.5, 0.0, "junction", 0.2, "none"),
        ("a", 1.5, 0.05, "straight", 1.0, "back_off"),
        ("a", 2.0, 0.0, "red_light+junction", 0.0, "none"),
        ("a", 3.0, 4.0, "straight", 4.0, "none"),
        # route b never stands.
        ("b", 0.0, 3.0, "straight", 3.0, "none"),
    ]
    log = tmp_path / "u.csv"
    with open(log, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(HEADER)
        w.writerows(rows)
    table = S.standing_causes(csv.DictReader(open(log)))
    assert table["a"] == {"held": 0.5, "planned": 1.0, "override": 0.5}
    assert table["b"] == {"held": 0.0, "planned": 0.0, "override": 0.0}
    md, total = S.markdown(table)
    assert total == {"held": 0.5, "planned": 1.0, "override": 0.5}
    assert "| **all** | **0.5** | **1.0** | **0.5** |" in md
