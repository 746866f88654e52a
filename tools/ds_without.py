#!/usr/bin/env python3
"""How much driving score each kind of infraction costs: every route's DS recomputed from its infraction counts
with CARLA's penalties (pedestrian 0.5, vehicle 0.6, static 0.65, red light 0.7, stop sign 0.8 per infraction, and
the outside-route-lanes share), then again with one kind (or several) left out. The route completion stays as
driven, so a route that ended early at a collision or deviation keeps its RC. The recomputed DS must match the
reported one, or the script stops.

usage: tools/ds_without.py STEM...   (reads STEM.json from `sim eval --out`; prints a Markdown table)"""
import json
from cli import positional

PENALTY = {"collisions_pedestrian": 0.5, "collisions_vehicle": 0.6, "collisions_static": 0.65, "red_lights": 0.7, "stop_signs": 0.8}
OUTSIDE = "outside lanes"
COLUMNS = [
    ("vehicle", ("collisions_vehicle",)),
    ("static", ("collisions_static",)),
    ("red light", ("red_lights",)),
    ("pedestrian", ("collisions_pedestrian",)),
    ("stop sign", ("stop_signs",)),
    (OUTSIDE, (OUTSIDE,)),
    ("vehicle + red light", ("collisions_vehicle", "red_lights")),
    ("vehicle + static + red light", ("collisions_vehicle", "collisions_static", "red_lights")),
]


def route_ds(r, without=()):
    score = 1.0
    for k, p in PENALTY.items():
        if k not in without:
            score *= p ** r[k]
    if OUTSIDE not in without:
        score *= 1 - r["outside_lanes_percent"] / 100
    return r["route_completion"] * score


def mean_ds(routes, without=()):
    return sum(route_ds(r, without) for r in routes) / len(routes)


def main(stems):
    print("| run | DS | " + " | ".join(f"without {c}" for c, _ in COLUMNS) + " |")
    print("|---|---:|" + "---:|" * len(COLUMNS))
    for stem in stems:
        d = json.load(open(f"{stem}.json"))
        routes = d["per_route"]
        ds = mean_ds(routes)
        if abs(ds - d["driving_score"]) > 1e-6:
            raise SystemExit(f"{stem}: recomputed DS {ds:.4f} but the run reports {d['driving_score']:.4f}")
        print(f"| {stem.split('/')[-1]} | {ds:.2f} | " + " | ".join(f"{mean_ds(routes, w):.2f}" for _, w in COLUMNS) + " |")


if __name__ == "__main__":
    main(positional(__doc__, 1))
