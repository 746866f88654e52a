"""Give trained weights TF++'s auxiliary BEV semantic head, as a warm start for fine-tuning with the BEV loss.

    tools/add_bev_head.py runs/best/lamps_ft2.safetensors runs/bev/start.safetensors [--seed 0]

The sidecar gets what `--preset lite_bev` changes (the BEV FPN at 32 channels, `aux.bev_semantic`), and the new
layers (`backbone.c5_conv`, `backbone.up_conv5`, `backbone.up_conv4`, `bev_semantic_decoder`) PyTorch's default
initialisation under the seed, as in a fresh model. Every other tensor is copied unchanged. Inference never runs the
new layers, so the result plans exactly as the input does until training changes the shared weights.
"""
import argparse
import sys
from pathlib import Path

import torch
import yaml
from safetensors.torch import load_file, save_file

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from endfuser_torch import model as M  # noqa: E402

BEV_CHANNELS = 32  # the lite_bev preset's (TF++: 64); see src/model/config.rs
NEW = ("backbone.c5_conv.", "backbone.up_conv5.", "backbone.up_conv4.", "bev_semantic_decoder.")


def add_bev_head(weights: Path, out: Path, seed: int = 0):
    side_in, side_out = weights.with_suffix(".yaml"), out.with_suffix(".yaml")
    if out.suffix != ".safetensors":
        raise SystemExit(f"{out}: must end in .safetensors (the sidecar takes its stem)")
    cfg = yaml.safe_load(side_in.read_text())
    if cfg.get("aux", {}).get("bev_semantic", False) or cfg["backbone"]["bev_fpn"]:
        raise SystemExit(f"{side_in}: the model already has the BEV FPN or head")
    cfg["name"] = f"{cfg['name']}_bev"
    cfg["backbone"]["bev_fpn"] = True
    cfg["backbone"]["bev_channels"] = BEV_CHANNELS
    cfg.setdefault("aux", {})["bev_semantic"] = True
    torch.manual_seed(seed)
    net = M.EnDfuserRef(cfg)
    src = load_file(weights)
    fresh = net.state_dict()
    missing = sorted(k for k in fresh if k not in src)
    unknown = sorted(k for k in src if k not in fresh)
    if unknown or any(not k.startswith(NEW) for k in missing):
        raise SystemExit(f"{weights}: does not match its sidecar: unknown {unknown[:3]}, missing {[k for k in missing if not k.startswith(NEW)][:3]}")
    for k, v in src.items():
        if v.shape != fresh[k].shape:
            raise SystemExit(f"{weights}: `{k}` is {tuple(v.shape)}, the sidecar says {tuple(fresh[k].shape)}")
    sd = {k: (src[k] if k in src else v.detach()).contiguous() for k, v in fresh.items()}
    out.parent.mkdir(parents=True, exist_ok=True)
    save_file(sd, out)
    side_out.write_text(yaml.safe_dump(cfg, sort_keys=False))
    print(f"{weights} -> {out} (+ {side_out.name}): {len(missing)} new tensors: {', '.join(sorted({k.rsplit('.', 1)[0] for k in missing}))}",
          file=sys.stderr)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("weights", type=Path, help="safetensors with its .yaml sidecar")
    ap.add_argument("out", type=Path, help="output .safetensors (its .yaml is written beside it)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the new layers' initialisation")
    a = ap.parse_args(argv)
    add_bev_head(a.weights, a.out, a.seed)


if __name__ == "__main__":
    main()
