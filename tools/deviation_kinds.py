#!/usr/bin/env python3
"""Where each route deviation of an evaluation happened: the seconds since the ego was last in a junction (the
uncertainty log's per-frame junction flag). A wrong turn shows up a few seconds after a junction, when the car is
30 m from its route; a drift off the lane can end anywhere.

usage: tools/deviation_kinds.py STEM...   (reads STEM.json from `sim eval --out` and its `--uncertainty-log`, STEM.csv or the
 committed STEM_uncertainty.csv.gz)"""
from cli import positional
from eval_logs import deviation_times, frames_by_route

for stem in positional(__doc__, 1):
    routes = frames_by_route(stem)
    gaps = []
    for name, t in deviation_times(stem).items():
        js = [float(r['t']) for r in routes[name] if r['junction'] == 'true' and float(r['t']) <= t]
        gaps.append(round(t - js[-1], 1) if js else None)
    near = sum(1 for g in gaps if g is not None and g <= 4.0)
    print(f"{stem}: {len(gaps)} deviations, {near} within 4 s of leaving a junction; gaps s: {sorted(g for g in gaps if g is not None)}")
