#!/usr/bin/env python3
"""The paper's categorisation of uncertain situations (its Fig. "Categories of uncertain situations"): the 100
highest-σ²_s events of one closed-loop evaluation, each put into the situation around it, next to how often the
same situations occur on all frames (a category's share among the spikes means little without its base rate).

An event is a frame whose σ²_s is the highest within ±GAP_S on its route (a greedy pick from the top, so one long
spike is one event). Its situation is the union of the `situation` labels of `sim eval --uncertainty-log` within
±WINDOW_S (the paper looks at "the frame sequences around" each spike). Categories, first match wins:
  agents + junction  an interaction with another agent while in or near a junction (the paper's "highly dynamic");
  agents             a leader within 15 m, a pedestrian near the route, a gap being judged, a forecast contact;
  traffic rule       a red light or stop sign within 20 m, no agent;
  junction           in or near a junction, nothing else;
  none               straight road with nothing around (the paper's "no clear source").
The paper also says that at an unexplained spike the car "either slows down during the spike or, if already
standing still, experiences the spike before accelerating": the ego speed at the peak and 1 s later is reported. Since σ²_s grows with
speed, each category's share is also given at the events' speeds (every ego-speed band's shares, weighted by the
events in it: 0–1, 1–3, 3–5, 5–7, 7+ m/s).

Usage: tools/spike_categories.py uncertainty.csv[.gz] out_stem [events]   → out_stem.md, out_stem.json, out_stem.png"""
import csv
import json
from collections import Counter, defaultdict
from pathlib import Path

from cli import positional
from eval_logs import SPEED_BANDS, open_log, speed_band

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

GAP_S = 2.0
WINDOW_S = 1.0
AFTER_S = 1.0
CATEGORIES = ["agents + junction", "agents", "traffic rule", "junction", "none"]
AGENTS = {"leader", "pedestrian", "yield", "hazard"}
RULES = {"red_light", "stop_sign"}


def parts_of(row):
    if "situation" in row:
        return set(row["situation"].split("+")) - {"straight"}
    # Logs written before the `situation` column: the two coarse flags only (agents and rules not told apart).
    p = set()
    if row["interaction"] == "true":
        p.add("hazard")
    if row["junction"] == "true":
        p.add("junction")
    return p


def category(parts):
    agents = bool(parts & AGENTS)
    if agents and "junction" in parts:
        return "agents + junction"
    if agents:
        return "agents"
    if parts & RULES:
        return "traffic rule"
    if "junction" in parts:
        return "junction"
    return "none"


def main():
    argv = positional(__doc__, 2, 3)
    log, stem = Path(argv[0]), Path(argv[1])
    n_events = int(argv[2]) if len(argv) > 2 else 100
    routes = defaultdict(list)
    reader = csv.DictReader(open_log(log))
    for r in reader:
        routes[r["route"]].append({"t": float(r["t"]), "speed": float(r["speed"]), "s2": float(r["sigma2_s"]), "parts": parts_of(r)})
    for frames in routes.values():
        frames.sort(key=lambda f: f["t"])

    def around(frames, t, half):
        return [f for f in frames if abs(f["t"] - t) <= half]

    # Every frame's windowed category: the base rate under the same window as the events, overall and per ego-speed
    # band (σ²_s grows with speed, so the events' speeds are over-represented in the fast categories).
    base, base_by_band = Counter(), defaultdict(Counter)
    for frames in routes.values():
        # Two pointers over the time-sorted frames keep this linear.
        lo = hi = 0
        for f in frames:
            while frames[lo]["t"] < f["t"] - WINDOW_S:
                lo += 1
            while hi < len(frames) and frames[hi]["t"] <= f["t"] + WINDOW_S:
                hi += 1
            c = category(set().union(*(g["parts"] for g in frames[lo:hi])))
            base[c] += 1
            base_by_band[speed_band(f["speed"])][c] += 1
    n_frames = sum(base.values())

    ranked = sorted(((f["s2"], name, i) for name, frames in routes.items() for i, f in enumerate(frames)), reverse=True)
    events, taken = [], defaultdict(list)
    for s2, name, i in ranked:
        f = routes[name][i]
        if any(abs(f["t"] - t) < GAP_S for t in taken[name]):
            continue
        taken[name].append(f["t"])
        parts = set().union(*(g["parts"] for g in around(routes[name], f["t"], WINDOW_S)))
        later = [g for g in routes[name] if f["t"] + AFTER_S - 0.05 <= g["t"] <= f["t"] + AFTER_S + 0.3]
        v1 = later[0]["speed"] if later else None
        events.append({"route": name, "t": f["t"], "sigma2_s": s2, "speed": f["speed"], "speed_after_1s": v1, "situation": sorted(parts), "category": category(parts)})
        if len(events) == n_events:
            break

    def behaviour(e):
        v0, v1 = e["speed"], e["speed_after_1s"]
        if v1 is None:
            return "route ended"
        if v0 < 0.5:
            return "pulls away" if v1 > v0 + 0.3 else "stays standing"
        return "slows" if v1 < v0 - 0.3 else ("speeds up" if v1 > v0 + 0.3 else "steady")

    for e in events:
        e["behaviour"] = behaviour(e)
    spikes = Counter(e["category"] for e in events)
    # The base rate at the events' speeds: each band's category shares, weighted by how many events fall in it.
    event_bands = Counter(speed_band(e["speed"]) for e in events)
    matched = Counter()
    for b, n in event_bands.items():
        total = sum(base_by_band[b].values())
        for c in CATEGORIES:
            matched[c] += n / len(events) * base_by_band[b][c] / total if total else 0.0
    out = {
        "log": str(log),
        "frames": n_frames,
        "events": len(events),
        "gap_s": GAP_S,
        "window_s": WINDOW_S,
        "has_situation_column": "situation" in reader.fieldnames,
        "sigma2_s_of_events": {"max": events[0]["sigma2_s"], "min": events[-1]["sigma2_s"]} if events else None,
        "categories": {c: {"events": spikes[c], "share_of_events": spikes[c] / max(len(events), 1), "share_of_frames": base[c] / max(n_frames, 1), "share_of_frames_at_event_speeds": matched[c]} for c in CATEGORIES},
        "speed_bands_m_s": SPEED_BANDS,
        "behaviour": {c: dict(Counter(e["behaviour"] for e in events if e["category"] == c)) for c in CATEGORIES},
        "list": events,
    }
    agents = sum(spikes[c] for c in ("agents + junction", "agents"))
    agents_base = sum(base[c] for c in ("agents + junction", "agents")) / max(n_frames, 1)
    out["agents_share_of_frames_at_event_speeds"] = matched["agents + junction"] + matched["agents"]
    out["agents_share_of_events"] = agents / max(len(events), 1)
    out["agents_share_of_frames"] = agents_base
    stem.parent.mkdir(parents=True, exist_ok=True)
    Path(f"{stem}.json").write_text(json.dumps(out, indent=1))

    md = [f"The {len(events)} highest-σ²_s events of `{log}` ({n_frames} inference frames; events ≥ {GAP_S:g} s apart on a route, "
          f"situation within ±{WINDOW_S:g} s; σ²_s {out['sigma2_s_of_events']['min']:.3f}–{out['sigma2_s_of_events']['max']:.3f}):", "",
          "| situation | events | share of events | share of all frames | at the events' speeds | ratio (speed-matched) | after 1 s |", "|---|---:|---:|---:|---:|---:|---|"]
    for c in CATEGORIES:
        k = out["categories"][c]
        ratio = k["share_of_events"] / k["share_of_frames_at_event_speeds"] if k["share_of_frames_at_event_speeds"] else float("nan")
        beh = ", ".join(f"{b} {n}" for b, n in sorted(out["behaviour"][c].items(), key=lambda x: -x[1]))
        md.append(f"| {c} | {k['events']} | {k['share_of_events']:.0%} | {k['share_of_frames']:.0%} | {k['share_of_frames_at_event_speeds']:.0%} | {ratio:.2f} | {beh} |")
    md += ["", f"Interactions with other agents: {agents} of {len(events)} events ({out['agents_share_of_events']:.0%}) against "
           f"{agents_base:.0%} of all frames ({out['agents_share_of_frames_at_event_speeds']:.0%} at the events' speeds). "
           "The paper: 83 of 100 (36 of them highly dynamic), 17 with no clear source."]
    Path(f"{stem}.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))

    fig, ax = plt.subplots(figsize=(8, 3.2))
    colours = ["#b2182b", "#ef8a62", "#fddbc7", "#67a9cf", "#bbbbbb"]
    bars = [(f"top {len(events)} σ²_s events", "share_of_events"), ("all frames", "share_of_frames"), ("all frames at\nthe events' speeds", "share_of_frames_at_event_speeds")]
    for row, (label, key) in enumerate(bars):
        shares = [out["categories"][c][key] for c in CATEGORIES]
        left = 0.0
        for c, share, col in zip(CATEGORIES, shares, colours):
            ax.barh(row, share, left=left, color=col, edgecolor="white", label=c if row == 0 else None)
            if share > 0.05:
                ax.text(left + share / 2, row, f"{share:.0%}", ha="center", va="center", fontsize=8)
            left += share
    ax.set_yticks(range(len(bars)), [b[0] for b in bars])
    ax.invert_yaxis()
    ax.set_xlim(0, 1)
    ax.set_xlabel("share")
    ax.legend(ncol=5, fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.3), frameon=False)
    ax.set_title(f"situations around the {len(events)} highest-σ²_s events ({log.name})", fontsize=9)
    fig.tight_layout()
    fig.savefig(f"{stem}.png", dpi=130)


if __name__ == "__main__":
    main()
