#!/usr/bin/env python3
"""Why a car stands on a free road: every inference frame of a `sim eval --uncertainty-log` run where the ego
stands (below 0.1 m/s) with none of the privileged reasons to wait around it (no red light, stop sign, leader,
pedestrian, gap or forecast contact around it: about the score's "free" standing), put into one of three causes:
  held     the controller asks to drive (desired speed at or over the 0.4 m/s brake threshold) and the car does not
           move: it is held by what it drove into;
  planned  the plan itself stands or crawls (desired speed under 0.4 m/s): the model does not go;
  override TF++'s creep or the back-off is driving the car.
Each frame stands for the time to the next one (the log holds the inference frames only). Per route and in total,
as a Markdown table; the per-route seconds as JSON.

usage: tools/standing_causes.py UNCERTAINTY.csv[.gz] OUT_STEM   → OUT_STEM.md, OUT_STEM.json
"""
import csv
import json
import sys
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from cli import positional  # noqa: E402
from eval_logs import open_log  # noqa: E402

STILL = 0.1
BRAKE_SPEED = 0.4
CAUSES = ("held", "planned", "override")


def cause(row):
    """The cause of a free standing frame, or None when the frame is not one."""
    # The log's situation is "straight" or "junction" when nothing else is around (else e.g. "leader+junction").
    if float(row["speed"]) >= STILL or row["situation"] not in ("straight", "junction"):
        return None
    if row.get("creep", "none") != "none":
        return "override"
    return "held" if float(row["desired_speed"]) >= BRAKE_SPEED else "planned"


def standing_causes(rows):
    """{route: {cause: seconds}} from the log rows in log order."""
    out = defaultdict(lambda: dict.fromkeys(CAUSES, 0.0))
    by_route = defaultdict(list)
    for r in rows:
        by_route[r["route"]].append(r)
    for route, frames in by_route.items():
        out[route]  # every route appears, also one that never stands
        for a, b in zip(frames, frames[1:] + [None]):
            c = cause(a)
            if c is not None:
                dt = (float(b["t"]) - float(a["t"])) if b is not None else 0.0
                out[route][c] += max(dt, 0.0)
    return dict(out)


def markdown(table):
    total = dict.fromkeys(CAUSES, 0.0)
    lines = ["| route | held (s) | planned (s) | override (s) |", "|---|---:|---:|---:|"]
    for route in sorted(table):
        t = table[route]
        for c in CAUSES:
            total[c] += t[c]
        lines.append(f"| {route} | {t['held']:.1f} | {t['planned']:.1f} | {t['override']:.1f} |")
    lines.append(f"| **all** | **{total['held']:.1f}** | **{total['planned']:.1f}** | **{total['override']:.1f}** |")
    return "\n".join(lines) + "\n", total


def main():
    log, stem = positional(__doc__, 2, 2)
    table = standing_causes(csv.DictReader(open_log(log)))
    md, total = markdown(table)
    Path(f"{stem}.md").write_text(md)
    Path(f"{stem}.json").write_text(json.dumps({"routes": table, "total": total}, indent=1))
    print(md, end="")


if __name__ == "__main__":
    main()
