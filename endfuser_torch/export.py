"""Export a PyTorch-trained EnDfuser to the node's format (safetensors + YAML sidecar), gated by parity: the Rust
runtime (`endfuser features`) must reproduce the PyTorch forward on the exported file, memory tokens and DDIM
candidates within a relative error of 1e-4, or nothing is left behind.

    python -m endfuser_torch.export runs/x/checkpoint.pt --out weights/x.safetensors [--frames DATA_ROOT]

The tensor names are the PyTorch module paths, which the Rust model mirrors, and the Rust loader is strict: a name
missing on either side fails the gate too.
"""
import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import torch
import yaml
from safetensors.torch import load_file, save_file

from . import model as M

ROOT = Path(__file__).resolve().parents[1]
BIN = ROOT / "target" / "release" / "endfuser"
RTOL = 1e-4
STEPS = 2
CANDIDATES = 16


class ParityError(SystemExit):
    pass


def rel_err(got, want):
    return ((got - want).abs().max() / want.abs().max().clamp_min(1e-12)).item()


def gate_inputs(cfg, frames, count=2, seed=0):
    """Inputs for the gate: real frames when a dataset is given (what the weights will see), else synthetic ones."""
    g = torch.Generator().manual_seed(seed)
    out = []
    for i in range(count):
        if frames is not None and len(frames) > 0:
            it = frames[(i * max(len(frames) // count, 1)) % len(frames)]
            x = {"image": it["image"][None].float(), "lidar": it["lidar"][None], "target_point": it["target_point"][None], "speed": it["speed"][None],
                 "command": it["command"][None]}
        else:
            h, w = cfg["backbone"]["image_size"]
            x = {"image": torch.rand(1, 3, h, w, generator=g) * 255, "lidar": torch.randint(0, 6, (1, 1, 256, 256), generator=g).float() / 5,
                 "target_point": torch.tensor([[15.0, -2.0]]), "speed": torch.tensor([[4.0]]),
                 "command": M.command_one_hot([1 + i])}  # LEFT, then RIGHT: a command model is checked on two
        x["noise"] = torch.randn(CANDIDATES, 8, 2, generator=g)
        out.append(x)
    return out


def export(net, cfg, out, frames=None):
    """Write `out` (.safetensors) and its .yaml sidecar from `net`, then check them with the Rust runtime; returns the
    relative errors, or raises ParityError after removing both files."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    side = out.with_suffix(".yaml")
    net = net.float().cpu().eval()
    save_file({k: v.detach().contiguous() for k, v in net.state_dict().items()}, out)
    side.write_text(yaml.safe_dump(cfg))
    errs = {}
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for i, x in enumerate(gate_inputs(cfg, frames)):
                inp, res = Path(tmp) / f"in{i}.safetensors", Path(tmp) / f"out{i}.safetensors"
                save_file({k: v.contiguous() for k, v in x.items()}, inp)
                r = subprocess.run([str(BIN), "features", "--weights", str(out), "--inputs", str(inp), "--output", str(res), "--steps", str(STEPS)],
                                   capture_output=True, text=True)
                if r.returncode != 0:
                    raise ParityError(f"export: the Rust runtime cannot load {out}: {r.stderr.strip()}")
                got = load_file(res)
                with torch.no_grad():
                    mem = net.encode(x["image"], x["lidar"], x["target_point"], x["speed"], x["command"])
                    cand = M.ddim(net, mem, x["noise"], STEPS)
                for name, want in [("memory", mem), ("candidates", cand)]:
                    if got[name].shape != want.shape:
                        raise ParityError(f"export: {name} is {tuple(got[name].shape)} in Rust, {tuple(want.shape)} in PyTorch")
                    errs[f"{name}[{i}]"] = rel_err(got[name], want)
        bad = {k: v for k, v in errs.items() if v > RTOL}
        if bad:
            raise ParityError(f"export: the Rust runtime differs from PyTorch beyond {RTOL:g} (relative max error): {bad}")
    except BaseException:
        out.unlink(missing_ok=True)
        side.unlink(missing_ok=True)
        raise
    print(f"exported {out} (+ {side.name}); Rust vs PyTorch relative max errors: " + ", ".join(f"{k} {v:.1e}" for k, v in errs.items()), file=sys.stderr)
    return errs


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint", type=Path, help="checkpoint.pt of endfuser_torch.train (config.yaml beside it)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--config", type=Path, help="model config YAML (default: config.yaml beside the checkpoint)")
    ap.add_argument("--frames", nargs="*", type=Path, default=[], help="dataset roots whose frames the gate runs on")
    a = ap.parse_args(argv)
    cfg = yaml.safe_load((a.config or a.checkpoint.parent / "config.yaml").read_text())
    net = M.EnDfuserRef(cfg)
    net.load_state_dict(torch.load(a.checkpoint, map_location="cpu", weights_only=True)["model"])
    frames = None
    if a.frames:
        from . import data as D

        frames = D.TfppDataset(D.find_routes(a.frames, True), cfg["backbone"]["image_size"], twins=False, bev=False)
    export(net, cfg, a.out, frames)


if __name__ == "__main__":
    main()
