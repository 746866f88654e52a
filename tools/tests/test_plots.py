"""The plotting scripts on small hand-made inputs: they run, write PNGs, and the uncertainty summary's group means
are the hand-computed ones."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
from PIL import Image

ROOT = Path(__file__).resolve().parents[2]
S = ROOT / "tools"


def run(*args):
    subprocess.run([sys.executable, *map(str, args)], check=True, capture_output=True, text=True)


def test_uncertainty_map_groups_and_png(tmp_path):
    log = tmp_path / "unc.csv"
    rows = ["route,t,x,y,speed,sigma2_s,sigma2_yaw,safety_brake,junction,interaction"]
    # Straight road: σ² 0.1 and 0.3 (mean 0.2); junction: 0.5; interaction: 0.7 → junction-or-interaction mean 0.6.
    for i, (s2, j, it) in enumerate([(0.1, "false", "false"), (0.3, "false", "false"), (0.5, "true", "false"), (0.7, "false", "true")]):
        rows.append(f"town100_route100001_rep0,{i * 0.5:.2f},{10 + i},{20 - i},5.0,{s2},1.0,false,{j},{it}")
    log.write_text("\n".join(rows) + "\n")
    Image.fromarray(np.full((100, 120, 3), 200, np.uint8)).save(tmp_path / "unc_town100.png")
    (tmp_path / "unc_town100.json").write_text(json.dumps({"x0": 0.0, "y1": 50.0, "m_per_px": 0.5, "width": 120, "height": 100}))
    run(S / "uncertainty_map.py", log, tmp_path / "map.png", tmp_path / "summary.json")
    s = json.loads((tmp_path / "summary.json").read_text())
    assert abs(s["straight"]["mean"] - 0.2) < 1e-9 and abs(s["junction_or_interaction"]["mean"] - 0.6) < 1e-9
    assert abs(s["ratio_junction_or_interaction_to_straight"] - 3.0) < 1e-9
    assert Image.open(tmp_path / "map.png").size[0] > 300


def test_gallery_and_training_curves(tmp_path):
    rng = np.random.default_rng(0)
    cands = np.cumsum(rng.uniform(0.5, 1.5, (16, 8, 2)) * [1, 0.1], 1).tolist()
    frame = {"route": "r", "t": 1.0, "sigma2_s": 0.8, "speed": 4.0, "candidates": cands, "speeds": rng.uniform(2, 6, 16).tolist(),
             "yaws_deg": rng.normal(0, 3, 16).tolist(), "selected": 3, "safety_brake": True, "bev": [0.0] * 65536, "junction": True, "interaction": False}
    (tmp_path / "g.json").write_text(json.dumps([frame, frame]))
    run(S / "gallery.py", tmp_path / "g.json", tmp_path / "g.png", 2)
    assert (tmp_path / "g.png").stat().st_size > 10_000
    m = [{"kind": "train", "epoch": 0, "step": s, "loss": 1 / s, "wall_s": s} for s in range(1, 30)]
    m.append({"kind": "val", "epoch": 1, "step": 29, "train_loss": 0.1, "wall_s": 30,
              "val": {"min_ade": 1, "min_fde": 2, "selected_ade": 3, "sigma2_s_mean": 0.5, "sigma2_s_median": 0.4, "sigma2_s_p90": 0.9, "loss": 0.2}})
    (tmp_path / "m.jsonl").write_text("\n".join(json.dumps(r) for r in m))
    run(S / "plot_training.py", tmp_path / "m.jsonl", tmp_path / "c.png")
    assert (tmp_path / "c.png").stat().st_size > 10_000
