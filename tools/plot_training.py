#!/usr/bin/env python3
"""Training curves from endfuser_torch.train's metrics.jsonl (the format the Rust trainer wrote too): loss (train, validation) and the per-epoch validation
metrics (minADE / minFDE over the candidates, ADE of the selected one, σ²_s), and the auxiliary BEV semantic loss and
mIoU when the run has them. Usage: tools/plot_training.py metrics.jsonl out.png"""
import json

from cli import positional

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

argv = positional(__doc__, 2, 2)
rows = [json.loads(line) for line in open(argv[0])]
train = [r for r in rows if r["kind"] == "train"]
val = [r for r in rows if r["kind"] == "val"]
bev = any("bev_loss" in r for r in train)
fig, ax = plt.subplots(1, 4 if bev else 3, figsize=(20 if bev else 15, 4))
ax[0].plot([r["step"] for r in train], [r["loss"] for r in train], lw=0.8, label="train (running mean per epoch)")
ax[0].plot([r["step"] for r in val], [r["val"]["loss"] for r in val], "o-", label="validation")
ax[0].set(xlabel="step", ylabel="x0 MSE (normalised)", yscale="log", title="DDPM x0 loss")
ax[0].legend()
ep = [r["epoch"] for r in val]
for k, lab in [("min_ade", "minADE (128 cand.)"), ("min_fde", "minFDE (128 cand.)"), ("selected_ade", "ADE of selected")]:
    ax[1].plot(ep, [r["val"][k] for r in val], "o-", label=lab)
ax[1].set(xlabel="epoch", ylabel="m", title="validation displacement")
ax[1].legend()
ax[2].plot(ep, [r["val"]["sigma2_s_mean"] for r in val], "o-", label="mean")
ax[2].plot(ep, [r["val"]["sigma2_s_median"] for r in val], "o-", label="median")
ax[2].plot(ep, [r["val"]["sigma2_s_p90"] for r in val], "o-", label="90th percentile")
ax[2].set(xlabel="epoch", ylabel="σ²_s (m/s)²", title="validation speed variance")
ax[2].legend()
if bev:
    t = [r for r in train if "bev_loss" in r]
    ax[3].plot([r["step"] for r in t], [r["bev_loss"] for r in t], lw=0.8, label="train CE")
    ax[3].plot([r["step"] for r in val], [r["val"]["bev_loss"] for r in val], "o-", label="validation CE")
    ax[3].plot([r["step"] for r in val], [r["val"]["bev_miou"] for r in val], "s-", label="validation mIoU")
    ax[3].set(xlabel="step", title="auxiliary BEV semantics (camera-visible pixels)")
    ax[3].legend()
fig.tight_layout()
fig.savefig(argv[1], dpi=110)
print(f"wrote {argv[1]}")
