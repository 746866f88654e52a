#!/usr/bin/env python3
"""Where each route deviation of an evaluation happened: the seconds since the ego was last in a junction (the
uncertainty log's per-frame junction flag). A wrong turn shows up a few seconds after a junction, when the car is
30 m from its route; a drift off the lane can end anywhere.

usage: deviation_kinds.py STEM...   (reads STEM.json from `sim eval --out` and STEM.csv from `--uncertainty-log`)"""
import csv, json, sys, re
from collections import defaultdict
for stem in sys.argv[1:]:
    d = json.load(open(stem + '.json'))
    rows = defaultdict(list)
    for r in csv.DictReader(open(stem + '.csv')):
        rows[r['route']].append((float(r['t']), r['junction'] == 'true'))
    gaps = []
    for pr in d['per_route']:
        for inf in pr['infractions']:
            m = re.match(r'RouteDeviation at ([\d.]+) s', inf)
            if m:
                t = float(m.group(1))
                js = [tt for tt, j in rows[pr['name']] if j and tt <= t]
                gaps.append(round(t - js[-1], 1) if js else None)
    near = sum(1 for g in gaps if g is not None and g <= 4.0)
    print(f"{stem}: {len(gaps)} deviations, {near} within 4 s of leaving a junction; gaps s: {sorted(g for g in gaps if g is not None)}")
