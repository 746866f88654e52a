#!/usr/bin/env python3
"""Average the weights of fine-tunes that share one starting point (a uniform "model soup", Wortsman et al. 2022).

    .venv/bin/python tools/soup.py OUT.safetensors A.safetensors B.safetensors [...]

Every floating tensor is the mean of the inputs' (BatchNorm running statistics too, as the soup paper does);
integer tensors (BatchNorm's num_batches_tracked) must agree or are taken from the first file, with a note.
The inputs must hold the same tensor names, shapes and dtypes, and their YAML sidecars (A.yaml next to
A.safetensors) the same model config; OUT.yaml is a copy of A's. Why: fine-tunes of one parent that learned
different things (turning, stopping behind a vehicle) can keep both when averaged, at the cost of nothing but one
closed-loop check.
"""
import sys
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file


def soup(paths):
    """The mean of the state dicts in `paths`; raises ValueError naming the file and tensor that do not fit."""
    dicts = [load_file(str(p)) for p in paths]
    first = dicts[0]
    for p, d in zip(paths[1:], dicts[1:]):
        if d.keys() != first.keys():
            extra = sorted(set(d) ^ set(first))
            raise ValueError(f"{p}: tensor names differ from {paths[0]}'s: {extra[:5]}")
        for k, t in d.items():
            if t.shape != first[k].shape or t.dtype != first[k].dtype:
                raise ValueError(f"{p}: {k} is {tuple(t.shape)} {t.dtype}, {paths[0]} has {tuple(first[k].shape)} {first[k].dtype}")
    out = {}
    for k, t in first.items():
        if t.is_floating_point():
            # Sum in float64 so that the mean does not depend on the files' order beyond rounding once.
            out[k] = (sum(d[k].double() for d in dicts) / len(dicts)).to(t.dtype).contiguous()
        else:
            if any(not torch.equal(d[k], t) for d in dicts[1:]):
                print(f"note: {k} differs between the inputs; {paths[0]}'s is kept", file=sys.stderr)
            out[k] = t.clone()
    return out


def yaml_of(p):
    return Path(p).with_suffix(".yaml")


def main(argv):
    if len(argv) < 3:
        print(__doc__.strip().splitlines()[2].strip(), file=sys.stderr)
        return 2
    out, ins = Path(argv[0]), [Path(a) for a in argv[1:]]
    if out in ins:
        print(f"{out} is also an input", file=sys.stderr)
        return 2
    configs = []
    for p in ins:
        if not p.is_file() or not yaml_of(p).is_file():
            print(f"{p}: missing (or its {yaml_of(p).name} sidecar is)", file=sys.stderr)
            return 1
        configs.append(yaml_of(p).read_text())
    for p, c in zip(ins[1:], configs[1:]):
        if c != configs[0]:
            print(f"{yaml_of(p)} differs from {yaml_of(ins[0])}: not the same model", file=sys.stderr)
            return 1
    try:
        weights = soup(ins)
    except ValueError as e:
        print(e, file=sys.stderr)
        return 1
    out.parent.mkdir(parents=True, exist_ok=True)
    save_file(weights, str(out))
    yaml_of(out).write_text(configs[0])
    print(f"wrote {out} ({len(weights)} tensors, mean of {len(ins)}) and {yaml_of(out).name}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
