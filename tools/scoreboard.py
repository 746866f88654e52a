#!/usr/bin/env python3
"""Every trained model's held-out, no-rule evaluation in one table and one plot, against the two closed-loop
checks (DS >= 60, sigma^2_s junction-or-interaction / straight >= 2), one row per weights file.

    .venv/bin/python tools/scoreboard.py OUT.md OUT.png [RESULTS_DIR]

The experiment records it scores left the tree; they are in git history. To rebuild the table:

    git archive eeba129 results | tar -x -C /tmp/eeba129 && tools/scoreboard.py out.md out.png /tmp/eeba129/results

Reads the `sim eval` JSONs in RESULTS_DIR (default results/) and RESULTS_DIR/experiments/ and keeps those on the held-out routes with no
safety rule, no naive slow-down and the default inference (2 DDIM steps, random pick, speed from the selected
candidate, brake below 0.4 m/s, uniform target points): the rows that can be set against the checks. A row
is one weights file in one world; its repetitions (seeds) are pooled as mean +- sample std. The sigma^2_s ratio is
read from each run's `*_uncertainty_summary.json` where one was committed.

Rows are picked by stem (ROWS); the settings check is a guard on top, as far as the JSONs record them: the oldest
lack `selection`, and none records the DDIM steps, so stems such as `eval_lite_medoid` or `steps8_eval_lite` are
kept out by not being listed.
"""
import json
import re
import statistics
from pathlib import Path

from ablation_table import cell, stats
from cli import positional

ROOT = Path(__file__).resolve().parent.parent
RES = ROOT / "results"

# (stem without _seedN, stop, what the weights are). Only labels: every number comes from the JSONs.
ROWS = [
    ("recovery_data_eval_lite", 11, "`lite` recipe + 20 DART recovery routes"),
    ("eval_lite", 12, "shipped `lite` (Table 1's no-rule row)"),
    ("deterministic_eval_lite", 12, "shipped, per-route sampling generators"),
    ("ema_eval_lite", 12, "shipped recipe, EMA weights"),
    ("bev_aux_w0.1_eval_lite", 13, "BEV semantic loss, weight 0.1"),
    ("bev_aux_w0.01_eval_lite", 13, "BEV semantic loss, weight 0.01"),
    ("lights_eval_lite", 14, "shipped recipe, world with lamps"),
    ("retrained_noheads_eval_lite", 21, "`train_lite.sh` from scratch (lamps hidden)"),
    ("lamps_eval_lite", 21, "shipped, driven with lamps"),
    ("wpnorm_eval_lite", 22, "waypoints normalised"),
    ("wpnorm_metric_eval_lite", 22, "waypoints normalised + metric loss"),
    ("spikes_eval_lite", 25, "shipped, rerun on a later machine"),
    ("shipped_here_eval_lite", 26, "shipped, rerun on a later machine"),
    ("wide_ft_eval_lite", 26, "shipped + wide-twin fine-tune"),
    ("turns_ft_eval_lite", 27, "wide-twin + turns oversampled x2"),
    ("turns45_ft_eval_lite", 27, "wide-twin + turns >= 45 deg oversampled"),
    ("vstop_ft_eval_lite", 28, "wide-twin + vehicle stops oversampled"),
    ("left_ft_eval_lite", 28, "wide-twin + left turns oversampled"),
    ("soup_turns_left_eval_lite", 29, "soup of the turns and left fine-tunes"),
    ("dagger_turns_ft_eval_lite", 29, "DAgger round 1 (best)"),
    ("dagger_turns2_ft_eval_lite", 30, "DAgger rounds 1 + 2, frame stride 2"),
    ("soup_dagt_dagt2_eval_lite", 30, "soup of DAgger rounds 1 and 2"),
    ("nored_ft_eval_lite", 30, "DAgger round 1, red-light frames dropped"),
    ("dagger_turns_ft_lampworld_eval_lite", 31, "DAgger round 1, driven with lamps"),
    ("lamps_dagger_ft_eval_lite", 31, "DAgger round 1's recipe, lamp world"),
    ("lamps_ft2_eval_lite", 32, "lamp-world recipe, 3 more epochs"),
    ("lamps_ft3_eval_lite", 32, "lamp-world recipe, 6 more epochs"),
    ("lamps_dagger2_ft_eval_lite", 33, "`lamps_ft2` + DAgger round 2, lamp world"),
    ("soup_ft2_dagger2_eval_lite", 34, "soup of `lamps_ft2` and its DAgger round 2"),
]
DEFAULTS = {"naive_kmh": 0.0, "selection": "random", "speed_from": "selected", "brake_speed": 0.4,
            "route_targets": "uniform"}


def runs_of(stem, res=RES):
    """The committed JSONs of one row: STEM.json (seed 0 in Table 1's naming) and STEM_seedN.json."""
    out = []
    for d in (res, res / "experiments"):
        for p in sorted(d.glob(stem + "*.json")):
            rest = p.stem[len(stem):]
            if rest == "" or re.fullmatch(r"_seed\d+", rest):
                out.append(p)
    return out


def admissible(run):
    if run.get("agent") != "model" or run.get("lambda") is not None or run.get("set", "test") != "test":
        return False
    # Keys that older binaries did not write held their default then.
    return all(run.get(k, v) == v for k, v in DEFAULTS.items()) and run.get("steps") in (None, 2)


def ratio_of(path):
    summary = path.with_name(path.stem + "_uncertainty_summary.json")
    if path.stem == "eval_lite":  # Table 1's seed-0 run keeps its summary under the plain name
        summary = path.with_name("uncertainty_summary.json")
    if not summary.exists():
        return None
    return json.loads(summary.read_text())["ratio_junction_or_interaction_to_straight"]


def world_of(run, stop):
    hidden = run.get("noise", {}).get("hide_light_heads")
    if hidden is None:  # runs older than `--hide-light-heads`: rows labelled before 14 had no lamps, later ones showed them
        return "no lamps" if stop < 14 else "lamps"
    return "lamps hidden" if hidden else "lamps"


def mean_std(xs):
    """Table 1's cell format (ablation_table.py): mean ± sample std, the mean alone for one run, a dash for none."""
    return cell(stats(xs)) if xs else "—"


def collect(res=RES, row_labels=ROWS):
    """One dict per row that has admissible runs: its DS, RC, IS and sigma^2_s ratios, one entry per run."""
    rows = []
    for stem, stop, what in row_labels:
        runs = [(p, json.loads(p.read_text())) for p in runs_of(stem, res)]
        runs = [(p, r) for p, r in runs if admissible(r)]
        if not runs:
            continue
        worlds = {world_of(r, stop) for _, r in runs}
        if len(worlds) != 1:
            raise ValueError(f"{stem}: runs in different worlds {sorted(worlds)}")
        ds = [r["driving_score"] for _, r in runs]
        ratios = [x for x in (ratio_of(p) for p, _ in runs) if x is not None]
        rows.append(dict(stem=stem, stop=stop, what=what, world=worlds.pop(), n=len(runs), ds=ds,
                         rc=[r["route_completion"] for _, r in runs], is_=[r["infraction_score"] for _, r in runs],
                         ratios=ratios))
    return rows


def main(out_md, out_png, res=RES):
    rows = collect(Path(res))
    best = max(rows, key=lambda r: statistics.mean(r["ds"]))
    all_ratios = [x for r in rows for x in r["ratios"]]
    md = ["# Every model against the closed-loop targets (DS ≥ 60, junction σ²_s ratio ≥ 2)", "",
          "Generated by `tools/scoreboard.py OUT.md OUT.png RESULTS_DIR`. The held-out routes, no safety rule, default inference. Each row is one "
          "weights file in one world, mean ± std over its repetitions (one number where there is one). The σ²_s ratio "
          "is junction-or-interaction ÷ straight road, from the runs with a committed uncertainty summary.", "",
          "| stop | weights | world | runs | DS | RC | IS | σ²_s ratio | stem |",
          "|---:|---|---|---:|---:|---:|---:|---:|---|"]
    for r in rows:
        md.append(f"| {r['stop']} | {r['what']} | {r['world']} | {r['n']} | {mean_std(r['ds'])} | {mean_std(r['rc'])} | "
                  f"{mean_std(r['is_'])} | {mean_std(r['ratios'])} | `{r['stem']}` |")
    best2 = max((r for r in rows if r["n"] > 1), key=lambda r: statistics.mean(r["ds"]))
    md += ["", f"- Check: DS ≥ 60. Best row: {best['what']} (stop {best['stop']}), DS {mean_std(best['ds'])} over "
           f"{best['n']} run(s); best over two or more: {best2['what']} (stop {best2['stop']}), {mean_std(best2['ds'])}.",
           f"- Check: σ²_s ratio ≥ 2. Highest single run: {max(all_ratios):.2f} over {len(all_ratios)} runs "
           "with a summary." if all_ratios else "- No run has an uncertainty summary.", ""]
    Path(out_md).write_text("\n".join(md))

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (a, b) = plt.subplots(2, 1, figsize=(11, 8), sharex=True)
    xs = range(len(rows))
    for i, r in zip(xs, rows):
        colour = {"no lamps": "tab:gray", "lamps hidden": "tab:blue", "lamps": "tab:orange"}[r["world"]]
        a.scatter([i] * len(r["ds"]), r["ds"], color=colour, s=18)
        a.plot([i - 0.3, i + 0.3], [statistics.mean(r["ds"])] * 2, color=colour, lw=2)
        if r["ratios"]:
            b.scatter([i] * len(r["ratios"]), r["ratios"], color=colour, s=18)
    a.axhline(60, color="tab:red", ls="--", lw=1, label="target: DS ≥ 60")
    b.axhline(2, color="tab:red", ls="--", lw=1, label="target: ratio ≥ 2")
    for colour, name in (("tab:gray", "no lamps"), ("tab:blue", "lamps hidden"), ("tab:orange", "lamps shown")):
        a.scatter([], [], color=colour, label=name)
    a.set_ylabel("DS, held-out, no rule")
    a.set_ylim(0, 100)
    a.legend(loc="upper left", fontsize=8)
    b.set_ylabel("σ²_s junction-or-interaction ÷ straight")
    b.set_ylim(0, 2.5)
    b.legend(loc="upper left", fontsize=8)
    b.set_xticks(list(xs))
    b.set_xticklabels([f"{r['stop']}: {r['what']}".replace("`", "") for r in rows], rotation=75, ha="right", fontsize=7)
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)


if __name__ == "__main__":
    main(*positional(__doc__, 2, 3))
