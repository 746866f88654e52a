"""tools/turn_speeds.py on four measurement files whose bearings and speeds are set by hand."""
import gzip
import json

import turn_speeds


def test_counts_by_hand(tmp_path, capsys):
    d = tmp_path / "route" / "measurements"
    d.mkdir(parents=True)
    # CARLA ego frame (y right): 45° left slow, 45° left fast, 20° right (not a turn at 30°), 60° right at 2 m/s.
    for i, (tp, v) in enumerate([([10, -10], 0.5), ([10, -10], 4.0), ([10, 3.6], 2.0), ([5, 8.66], 2.0)]):
        with gzip.open(d / f"{i:04d}.json.gz", "wt") as f:
            json.dump({"target_point": tp, "speed": v}, f)
    c, n = turn_speeds.counts(turn_speeds.frames(tmp_path), 30.0)
    assert n == 4
    assert c[("left", "< 1 m/s")] == 1 and c[("left", "3+ m/s")] == 1 and c[("right", "1-3 m/s")] == 1
    assert sum(c.values()) == 3
    # At 15° the 20° right frame turns too.
    assert sum(turn_speeds.counts(turn_speeds.frames(tmp_path), 15.0)[0].values()) == 4
    turn_speeds.main([str(tmp_path), str(tmp_path)])
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert last == "| all | 8 | 2 | 0 | 2 | 0 | 2 | 0 |"
