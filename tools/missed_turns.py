#!/usr/bin/env python3
"""Missed turns against made ones: every junction visit of an evaluation where the target point told the car to
turn, with what the plan did. Reads the uncertainty log's target point and plan columns (ego frame, REP-103:
x forward, y left; written by `sim eval --uncertainty-log`).

A visit is a run of consecutive frames with the junction flag; its window runs from 2 s before it to 4 s after it.
It is a turn when the target point's bearing reaches 45° on some frame of the window, and missed when the route
deviation comes within 8 s of the visit's end. On a turn the plan "drops" it on the first frame after the car
enters the junction where the plan's bearing at 2 s is under 5° towards the target's side while the target is
still at 45° or more: the plan goes straight on although the instruction points into the turn.

Per turn: the ego speed at the junction entry, the largest target bearing before any drop, whether and at which
target bearing the plan dropped the turn, and the largest target bearing of the window. Pooled over several runs,
also whether a red light was within LOG_RED_LIGHT_M (the log's situation names `red_light`) from RED_BEFORE_S
before entry to RED_AFTER_S after it: with the lamps hidden the model cannot see why the expert stopped there.

usage: tools/missed_turns.py STEM...   (with several, also a table of all their turns pooled by side and entry speed; reads STEM.json from `sim eval --out` and its `--uncertainty-log`, STEM.csv or the
 committed STEM_uncertainty.csv.gz)"""
import math
import sys

from cli import positional
from eval_logs import deviation_times, frames_by_route

TURN_DEG, DROP_DEG, BEFORE_S, AFTER_S, MISSED_WITHIN_S, RED_BEFORE_S, RED_AFTER_S = 45.0, 5.0, 2.0, 4.0, 8.0, 5.0, 1.0
LOG_RED_LIGHT_M = 20.0  # m: how near a red light is when the log names `red_light` (src/sim/episode.rs RULE_AHEAD_M)


def bearing(p):
    return math.degrees(math.atan2(p[1], p[0]))


def junction_visits(frames):
    """(first, last) frame indices of each run of junction frames."""
    out, i = [], 0
    while i < len(frames):
        if frames[i]["junction"]:
            j = i
            while j + 1 < len(frames) and frames[j + 1]["junction"]:
                j += 1
            out.append((i, j))
            i = j + 1
        else:
            i += 1
    return out


def turns(stem):
    deviation = deviation_times(stem)
    routes = {}
    for name, rows in frames_by_route(stem).items():
        if "tp_x" not in rows[0]:
            sys.exit(f"{stem}'s log has no target-point columns (written by a `sim eval --uncertainty-log` without the tp_x / tp_y columns)")
        routes[name] = [{"t": float(r["t"]), "junction": r["junction"] == "true", "speed": float(r["speed"]),
                         "tp": bearing((float(r["tp_x"]), float(r["tp_y"]))), "red": "red_light" in r.get("situation", ""),
                         "plan": bearing((float(r["plan_end_x"]), float(r["plan_end_y"])))} for r in rows]
    out = []
    for name, frames in routes.items():
        for entry, last in junction_visits(frames):
            t0, t1 = frames[entry]["t"] - BEFORE_S, frames[last]["t"] + AFTER_S
            window = [f for f in frames if t0 <= f["t"] <= t1]
            peak = max(window, key=lambda f: abs(f["tp"]))
            if abs(peak["tp"]) < TURN_DEG:
                continue
            side = math.copysign(1.0, peak["tp"])
            inside = [f for f in window if f["t"] >= frames[entry]["t"]]
            drop = next((f for f in inside if side * f["tp"] >= TURN_DEG and side * f["plan"] < DROP_DEG), None)
            before = [f for f in window if drop is None or f["t"] < drop["t"]]
            dev = deviation.get(name)
            out.append({"route": name, "t": frames[entry]["t"], "side": "left" if side > 0 else "right",
                        "missed": dev is not None and frames[last]["t"] - 1.0 <= dev <= frames[last]["t"] + MISSED_WITHIN_S,
                        "entry_speed": frames[entry]["speed"], "peak_before_drop": max(side * f["tp"] for f in before) if before else float("nan"),
                        "drop_at": side * drop["tp"] if drop else None, "peak": abs(peak["tp"]),
                        "red_before": any(f["red"] for f in frames if frames[entry]["t"] - RED_BEFORE_S <= f["t"] <= frames[entry]["t"] + RED_AFTER_S)})
    return out, len(deviation)


def mean(v):
    v = list(v)
    return sum(v) / len(v) if v else float("nan")


SLOW_ENTRY = 3.0  # m/s: the pooled table's split


def by_side_and(rows, labels, label_of):
    """{(side, label): [made, missed]} for each side and each of `labels`, a turn's label being label_of(turn)."""
    out = {(side, label): [0, 0] for side in ("left", "right") for label in labels}
    for r in rows:
        out[(r["side"], label_of(r))][r["missed"]] += 1
    return out


def by_entry_speed(rows):
    """{(side, "slow" | "fast"): [made, missed]}: turns entered under SLOW_ENTRY m/s are slow."""
    return by_side_and(rows, ("slow", "fast"), lambda r: "slow" if r["entry_speed"] < SLOW_ENTRY else "fast")


def by_red_light(rows):
    """{(side, "red light" | "no red light"): [made, missed]}, by a red light within LOG_RED_LIGHT_M just before the entry."""
    return by_side_and(rows, ("red light", "no red light"), lambda r: "red light" if r["red_before"] else "no red light")


def print_pooled(title, column, table):
    print(f"\n{title}:\n")
    print(f"| side | {column} | turns | missed | missed % |\n|---|---|---:|---:|---:|")
    for (side, label), (made, missed) in table.items():
        n = made + missed
        print(f"| {side} | {label} | {n} | {missed} | {100 * missed / n if n else float('nan'):.0f} % |")


def main(stems):
    pooled = []
    for stem in stems:
        rows, deviations = turns(stem)
        print(f"\n{stem}: {len(rows)} turns (target ≥ {TURN_DEG:.0f}° off the heading at a junction), {deviations} route deviations\n")
        print("| turns | count | left / right | entry speed m/s | plan dropped the turn | target bearing at the drop ° | largest target bearing before any drop ° |")
        print("|---|---:|---|---:|---:|---:|---:|")
        for label, group in (("made", [r for r in rows if not r["missed"]]), ("missed", [r for r in rows if r["missed"]])):
            drops = [r["drop_at"] for r in group if r["drop_at"] is not None]
            lefts = sum(r["side"] == "left" for r in group)
            print(f"| {label} | {len(group)} | {lefts} / {len(group) - lefts} | {mean(r['entry_speed'] for r in group):.2f} | {len(drops)} | "
                  f"{mean(drops):.0f} | {mean(r['peak_before_drop'] for r in group):.0f} |")
        for r in rows:
            drop = f"dropped at {r['drop_at']:.0f}°" if r["drop_at"] is not None else "kept"
            print(f"  {'MISSED' if r['missed'] else 'made  '} {r['route']} t {r['t']:6.1f} s {r['side']:5}: entry {r['entry_speed']:.1f} m/s, "
                  f"{drop}, peak before {r['peak_before_drop']:.0f}°, peak {r['peak']:.0f}°")
        pooled += rows
    if len(stems) > 1:
        print_pooled(f"All {len(stems)} runs pooled, by side and entry speed (slow: under {SLOW_ENTRY:.0f} m/s)", "entry", by_entry_speed(pooled))
        print_pooled(f"All {len(stems)} runs pooled, by side and a red light within {LOG_RED_LIGHT_M:.0f} m from {RED_BEFORE_S:.0f} s before the entry to {RED_AFTER_S:.0f} s after", "before the junction", by_red_light(pooled))


if __name__ == "__main__":
    main(positional(__doc__, 1))
