"""Give trained weights TF++'s driving-command input, as a warm start for fine-tuning a command model.

    tools/add_command_input.py weights/lite.safetensors runs/cmd/start.safetensors

The speed token's first layer (`cond.speed_mlp.0.weight`, d x 1) gets six zero columns for the command one-hot
(d x 7), and the YAML sidecar `denoiser.use_discrete_command: true`. With zero columns the network computes what it
computed before for every command; training then learns the columns (their gradient is the one-hot times the
upstream gradient, not zero). Everything else is copied unchanged.
"""
import argparse
import sys
from pathlib import Path

import torch
import yaml
from safetensors.torch import load_file, save_file

KEY = "cond.speed_mlp.0.weight"
COMMANDS = 6


def add_command_input(weights: Path, out: Path):
    side_in, side_out = weights.with_suffix(".yaml"), out.with_suffix(".yaml")
    if out.suffix != ".safetensors":
        raise SystemExit(f"{out}: must end in .safetensors (the sidecar takes its stem)")
    cfg = yaml.safe_load(side_in.read_text())
    if cfg["denoiser"].get("use_discrete_command", False):
        raise SystemExit(f"{side_in}: the model already reads the command")
    sd = load_file(weights)
    w = sd.get(KEY)
    if w is None or w.dim() != 2 or w.shape[1] != 1:
        raise SystemExit(f"{weights}: `{KEY}` is {None if w is None else tuple(w.shape)}, expected (d, 1)")
    sd[KEY] = torch.cat([w, w.new_zeros(w.shape[0], COMMANDS)], 1).contiguous()
    cfg["denoiser"]["use_discrete_command"] = True
    out.parent.mkdir(parents=True, exist_ok=True)
    save_file(sd, out)
    side_out.write_text(yaml.safe_dump(cfg, sort_keys=False))
    print(f"{weights} -> {out} (+ {side_out.name}): {KEY} {tuple(w.shape)} -> {tuple(sd[KEY].shape)}", file=sys.stderr)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("weights", type=Path, help="safetensors with its .yaml sidecar")
    ap.add_argument("out", type=Path, help="output .safetensors (its .yaml is written beside it)")
    a = ap.parse_args(argv)
    add_command_input(a.weights, a.out)


if __name__ == "__main__":
    main()
