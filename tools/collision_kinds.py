#!/usr/bin/env python3
"""What the ego was doing at each vehicle collision of an evaluation: the uncertainty log's frame nearest the
collision (within 0.3 s) gives the ego speed and the privileged situation (`situation`: a leader within 15 m on
the route, a junction, ...). Collisions while a leader is near are the car driving into the vehicle ahead; a
contact that lasts is counted again every 5 s, as CARLA's CollisionTest does, so slow pushing shows up as
several at the same place.

usage: tools/collision_kinds.py STEM...   (reads STEM.json from `sim eval --out` and its `--uncertainty-log`, STEM.csv or
 the committed STEM_uncertainty.csv.gz; prints a Markdown table)"""
import json
from collections import Counter

from cli import positional
from eval_logs import frames_by_route, infraction_times

NEAR_S = 0.3
KINDS = ["leader, standing", "leader, 0.5-3 m/s", "leader, 3+ m/s", "junction, no leader", "other"]


def kind(frame):
    speed = float(frame["speed"])
    if "leader" in frame["situation"]:
        return KINDS[0] if speed < 0.5 else KINDS[1] if speed < 3.0 else KINDS[2]
    return KINDS[3] if frame["junction"] == "true" else KINDS[4]


print("| run | vehicle collisions | per km | " + " | ".join(KINDS) + " | not in the log |")
print("|---|---:|---:|" + "---:|" * (len(KINDS) + 1))
for stem in positional(__doc__, 1):
    routes = frames_by_route(stem)
    km = json.load(open(f"{stem}.json"))["km_driven"]
    counts = Counter()
    for name, times in infraction_times(stem, "CollisionVehicle").items():
        frames = routes.get(name, [])
        for t in times:
            near = min(frames, key=lambda f: abs(float(f["t"]) - t), default=None)
            counts[kind(near) if near is not None and abs(float(near["t"]) - t) <= NEAR_S else "missing"] += 1
    total = sum(counts.values())
    print(f"| {stem.split('/')[-1]} | {total} | {total / km:.2f} | " + " | ".join(str(counts[k]) for k in KINDS) + f" | {counts['missing']} |")
