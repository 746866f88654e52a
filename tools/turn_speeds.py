#!/usr/bin/env python3
"""How many saved frames of a TF++-layout dataset turn, by side and by ego speed.

    python3 tools/turn_speeds.py [--min-deg 30] DATA_DIR [DATA_DIR ...]

A frame turns when its target point lies `--min-deg` or more off the heading (the trainer's --turn-min-deg;
target_point is CARLA ego frame, y right, so a negative bearing is a left turn). Why: closed loop, the turns the
models miss are entered slower than the ones they make (tools/missed_turns.py), and a model can only learn a slow turn
from slow turning frames. Prints a Markdown table: one row per dataset, and a total row when there are several.
"""
import argparse
import gzip
import json
import math
from pathlib import Path

BINS = [(0.0, 1.0, "< 1 m/s"), (1.0, 3.0, "1-3 m/s"), (3.0, math.inf, "3+ m/s")]


def frames(root):
    """(speed m/s, target bearing deg, CARLA sign) of every measurements/*.json.gz under `root`."""
    for f in sorted(Path(root).rglob("measurements/*.json.gz")):
        with gzip.open(f, "rt") as fh:
            m = json.load(fh)
        tp = m["target_point"]
        yield float(m["speed"]), math.degrees(math.atan2(tp[1], tp[0]))


def counts(rows, min_deg):
    """{(side, bin label): frames} and the number of frames."""
    out = {(s, b[2]): 0 for s in ("left", "right") for b in BINS}
    n = 0
    for v, bearing in rows:
        n += 1
        side = "left" if bearing <= -min_deg else "right" if bearing >= min_deg else None
        if side:
            label = next(b[2] for b in BINS if b[0] <= v < b[1])
            out[(side, label)] += 1
    return out, n


def table(named_counts):
    cols = [(s, b[2]) for s in ("left", "right") for b in BINS]
    lines = ["| data | frames | " + " | ".join(f"{s}, {b}" for s, b in cols) + " |",
             "|---|---:|" + "---:|" * len(cols)]
    for name, (c, n) in named_counts:
        lines.append(f"| {name} | {n} | " + " | ".join(str(c[k]) for k in cols) + " |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument("--min-deg", type=float, default=30.0)
    ap.add_argument("data", nargs="+")
    a = ap.parse_args(argv)
    rows = [(d, counts(frames(d), a.min_deg)) for d in a.data]
    if len(rows) > 1:
        total = {k: sum(c[k] for _, (c, _) in rows) for k in rows[0][1][0]}
        rows.append(("all", (total, sum(n for _, (_, n) in rows))))
    print(table(rows))


if __name__ == "__main__":
    main()
