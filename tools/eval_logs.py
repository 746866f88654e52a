"""Reading what `sim eval` writes, for the analysis scripts: the results JSON (`--out`) and the per-frame
uncertainty log (`--uncertainty-log`, plain or gzipped as committed under results/)."""
import csv
import gzip
import json
import re
from collections import defaultdict
from pathlib import Path


def open_log(path):
    path = Path(path)
    return gzip.open(path, "rt") if path.suffix == ".gz" else open(path)


def log_of(stem):
    """The uncertainty log beside STEM.json: STEM.csv as `sim eval` is usually run, or the committed
    STEM_uncertainty.csv.gz."""
    for name in (f"{stem}.csv", f"{stem}.csv.gz", f"{stem}_uncertainty.csv.gz"):
        if Path(name).exists():
            return Path(name)
    raise SystemExit(f"no uncertainty log for {stem} ({stem}.csv, {stem}.csv.gz or {stem}_uncertainty.csv.gz)")


def frames_by_route(stem):
    """The log's rows (csv.DictReader dicts, strings), grouped by route in log order."""
    routes = defaultdict(list)
    for r in csv.DictReader(open_log(log_of(stem))):
        routes[r["route"]].append(r)
    return routes


# Ego-speed bands (m/s, lower edges) for speed-matched comparisons: σ²_s grows with speed.
SPEED_BANDS = [0.0, 1.0, 3.0, 5.0, 7.0]


def speed_band(speed):
    """Index of the band of SPEED_BANDS that holds `speed` (a logged speed, never negative)."""
    return max(i for i, lo in enumerate(SPEED_BANDS) if speed >= lo)


def infractions_in(results, kind):
    """Route name -> the times (s) of its infractions of `kind` (e.g. "CollisionVehicle"), from a results JSON
    already read; routes without one are left out."""
    out = defaultdict(list)
    for pr in results["per_route"]:
        for inf in pr["infractions"]:
            m = re.match(rf"{kind} at ([\d.]+) s", inf)
            if m:
                out[pr["name"]].append(float(m.group(1)))
    return dict(out)


def infraction_times(stem, kind):
    """infractions_in for STEM.json."""
    return infractions_in(json.load(open(f"{stem}.json")), kind)


def deviation_times(stem):
    """Route name -> the time (s) of its route deviation, from STEM.json; routes without one are left out."""
    return {name: ts[0] for name, ts in infraction_times(stem, "RouteDeviation").items()}
