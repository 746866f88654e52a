#!/usr/bin/env python3
"""Does σ²_s rise before a collision? (The paper's Fig. 6b.) Every collision of a closed-loop evaluation, σ²_s of
the inference frames in the seconds around it, aligned at the collision and averaged in 0.5 s bins, next to what
the same frames' speeds predict: σ²_s grows with speed, and a car slowing before an impact would show a fall that
says nothing about uncertainty. The expected value of a frame is the mean σ²_s of all the run's frames in its
ego-speed band (0–1, 1–3, 3–5, 5–7, 7+ m/s).

A collision within MERGE_S of an earlier one on the same route is the same contact (a scrape counted again) and is
left out; so is one with less than WINDOW_S of log before it.

usage: tools/sigma_before_collisions.py RESULTS.json UNCERTAINTY.csv[.gz] OUT_STEM   → OUT_STEM.md, .json, .png
(`sim eval --out RESULTS.json --uncertainty-log UNCERTAINTY.csv`)"""
import csv
import json
from collections import defaultdict
from pathlib import Path

from cli import positional
from eval_logs import infractions_in, open_log, speed_band

WINDOW_S = 5.0
AFTER_S = 1.0
BIN_S = 0.5
MERGE_S = 5.0
KINDS = ("CollisionVehicle", "CollisionPedestrian", "CollisionStatic")


def collisions(results):
    """(route, time, kind) of every collision, repeated contacts merged."""
    times = {kind: infractions_in(results, kind) for kind in KINDS}
    out = []
    for pr in results["per_route"]:
        events = sorted((t, kind) for kind in KINDS for t in times[kind].get(pr["name"], []))
        last = -1e9
        for t, kind in events:
            if t - last >= MERGE_S:
                out.append((pr["name"], t, kind))
            last = t
    return out


def analyse(results, rows):
    frames = defaultdict(list)
    for r in rows:
        frames[r["route"]].append((float(r["t"]), float(r["speed"]), float(r["sigma2_s"])))
    by_band = defaultdict(list)
    for fs in frames.values():
        for _, v, s in fs:
            by_band[speed_band(v)].append(s)
    band_mean = {b: sum(v) / len(v) for b, v in by_band.items()}
    nbins = int(round((WINDOW_S + AFTER_S) / BIN_S))
    offsets = [-WINDOW_S + (i + 0.5) * BIN_S for i in range(nbins)]
    used, skipped = [], []
    for route, tc, kind in collisions(results):
        fs = frames.get(route, [])
        if not fs or fs[0][0] > tc - WINDOW_S or fs[-1][0] < tc:
            skipped.append({"route": route, "t": tc, "kind": kind})
            continue
        obs, exp = [[] for _ in range(nbins)], [[] for _ in range(nbins)]
        for t, v, s in fs:
            i = int((t - tc + WINDOW_S) // BIN_S)
            if 0 <= i < nbins:
                obs[i].append(s)
                exp[i].append(band_mean[speed_band(v)])
        mean = lambda v: sum(v) / len(v) if v else None  # noqa: E731
        used.append({"route": route, "t": tc, "kind": kind, "observed": [mean(v) for v in obs], "expected": [mean(v) for v in exp]})

    def across(key, i, events):
        v = [e[key][i] for e in events if e[key][i] is not None]
        return sum(v) / len(v) if v else None

    def window(e, key, lo, hi):
        v = [x for o, x in zip(offsets, e[key]) if lo <= o < hi and x is not None]
        return sum(v) / len(v) if v else None

    rises = [e for e in used if None not in (window(e, "observed", -1, 0), window(e, "observed", -WINDOW_S, -3))]
    return {
        "window_s": WINDOW_S, "after_s": AFTER_S, "bin_s": BIN_S, "merge_s": MERGE_S,
        "frames": sum(len(f) for f in frames.values()),
        "speed_band_mean_sigma2_s": {f"band{b}": m for b, m in sorted(band_mean.items())},
        "offsets_s": offsets,
        "observed_mean": [across("observed", i, used) for i in range(nbins)],
        "expected_mean": [across("expected", i, used) for i in range(nbins)],
        "collisions": len(used), "skipped": skipped,
        "by_kind": {k: sum(e["kind"] == k for e in used) for k in KINDS},
        "last_second_over_first_two": {
            "observed": [window(e, "observed", -1, 0) / window(e, "observed", -WINDOW_S, -3) for e in rises],
            "expected": [window(e, "expected", -1, 0) / window(e, "expected", -WINDOW_S, -3) for e in rises if window(e, "expected", -WINDOW_S, -3)],
        },
        "events": used,
    }


def median(v):
    v = sorted(v)
    return (v[(len(v) - 1) // 2] + v[len(v) // 2]) / 2 if v else float("nan")


def write(res, stem):
    r = res["last_second_over_first_two"]
    fmt = lambda x: "–" if x is None else f"{x:.3f}"  # noqa: E731
    lines = [
        f"{res['collisions']} collisions ({', '.join(f'{k[9:].lower()} {n}' for k, n in res['by_kind'].items())}; "
        f"{len(res['skipped'])} without {res['window_s']:.0f} s of log before them left out), {res['frames']} frames.",
        "",
        "| seconds to the collision | σ²_s, mean over collisions | expected at the frames' speeds | ratio |",
        "|---|---|---|---|",
    ]
    for o, a, b in zip(res["offsets_s"], res["observed_mean"], res["expected_mean"]):
        lines.append(f"| {o:+.2f} | {fmt(a)} | {fmt(b)} | {fmt(a / b) if a is not None and b else '–'} |")
    lines += ["", f"σ²_s in the last second over the mean of −5…−3 s, per collision: median {median(r['observed']):.2f} "
              f"(rises in {sum(x > 1 for x in r['observed'])} of {len(r['observed'])}); the speeds alone predict a median "
              f"{median(r['expected']):.2f}."]
    Path(f"{stem}.md").write_text("\n".join(lines) + "\n")
    Path(f"{stem}.json").write_text(json.dumps(res, indent=1) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    for e in res["events"]:
        ax.plot(res["offsets_s"], e["observed"], color="0.8", lw=0.7)
    ax.plot(res["offsets_s"], res["observed_mean"], color="C3", lw=2, label="σ²_s, mean over collisions")
    ax.plot(res["offsets_s"], res["expected_mean"], color="C0", lw=2, ls="--", label="expected at the frames' speeds")
    ax.axvline(0, color="k", lw=0.8)
    ax.set_xlabel("seconds to the collision")
    ax.set_ylabel("σ²_s (m/s)²")
    ax.set_title(f"σ²_s around {res['collisions']} collisions")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(f"{stem}.png", dpi=120)


def main():
    results_json, log, stem = positional(__doc__, 3, 3)
    results = json.load(open(results_json))
    rows = list(csv.DictReader(open_log(log)))
    res = analyse(results, rows)
    write(res, stem)
    print(Path(f"{stem}.md").read_text())


if __name__ == "__main__":
    main()
