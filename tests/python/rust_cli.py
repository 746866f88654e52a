"""What the Python tests share: the Rust CLI, its presets, and the tolerance every Rust-vs-PyTorch comparison uses."""
import os
import subprocess
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[2]
BIN = ROOT / "target" / "release" / "endfuser"


def endfuser(*args):
    """Run `endfuser ARGS` (quiet logs) and return its stdout; fails the test with its stderr."""
    r = subprocess.run([str(BIN), *map(str, args)], capture_output=True, text=True, env={**os.environ, "RUST_LOG": "warn"})
    assert r.returncode == 0, r.stderr
    return r.stdout


def preset(name):
    return yaml.safe_load(endfuser("config", name))


def close(name, got, want, rtol=1e-3):
    """max |got − want| within rtol of the tensor's scale (plus a small absolute floor); returns the relative error."""
    assert got.shape == want.shape, f"{name}: {tuple(got.shape)} vs {tuple(want.shape)}"
    err = (got - want).abs().max().item()
    scale = want.abs().max().item()
    assert err <= rtol * scale + 1e-4, f"{name}: max error {err:.3g} at scale {scale:.3g}"
    return err / max(scale, 1e-12)


def backbone_errors(got, want):
    """Every backbone output of `endfuser features` (`got`) against a PyTorch backbone forward (`want`), each within
    `close`'s tolerance; prints and returns the relative errors."""
    errs = {}
    for i, (im, li) in enumerate(want["stages"]):
        errs[f"stage{i}.image"] = close(f"stage{i}.image", got[f"stage{i}.image"], im)
        errs[f"stage{i}.lidar"] = close(f"stage{i}.lidar", got[f"stage{i}.lidar"], li)
    for k in ["lidar_features", "image_grid", "bev_features"]:
        errs[k] = close(k, got[k], want[k])
    print("relative max errors:", {k: f"{v:.1e}" for k, v in errs.items()})
    return errs
