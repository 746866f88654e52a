#!/usr/bin/env bash
# Train the shipped lite model (weights/lite.safetensors) from scratch on a 2-core CPU in about 70 minutes:
#   1. expert drives in 12 training towns (seeds 0-11; the evaluation towns are 100-103), TF++ layout with the
#      camera-shift copy (rgb_augmented/), ~14 min (skipped when <workdir>/data is already there). With
#      --hide-light-heads: the shipped weights were trained in a world whose traffic lights had no visible lamps, and
#      this renders the sensors as they were then (the lights still govern traffic and the expert);
#   2. `endfuser train` (DDPM x0 loss, AdamW amsgrad 3e-4, wd 0.01, camera-shift augmentation 0.5, colour jitter),
#      ego-speed input noise 1 m/s, 7 epochs (~54 min here), with --libtorch-adamw: the optimiser and seeding that
#      wrote the shipped weights, so that the script rewrites them bit for bit. A fixed epoch count, not a time budget, so that a
#      slower machine trains the same weights, only later (the shipped run was `--epochs 40 --max-minutes 50`, which
#      stopped after epoch 7);
#   3. the final checkpoint + its YAML sidecar copied to weights/, the curves to weights/lite_curves.png.
# Usage: launch_scripts/train_lite.sh [workdir]   (default: runs/train_lite; the data goes to <workdir>/data)
# Environment: ROUTES (40), EPOCHS (7), SEED (0), HIDE_LIGHT_HEADS (1; 0 trains in today's world with lamps, the
# variable eval_ablation.sh reads with default 0), and
# MINUTES to stop after the epoch that passes a wall-time budget.
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
cd "$ROOT"
source launch_scripts/env.sh
WORK="${1:-runs/train_lite}"
ROUTES="${ROUTES:-40}"
EPOCHS="${EPOCHS:-7}"
MINUTES="${MINUTES:-}"
HEADS_FLAG=$( [ "${HIDE_LIGHT_HEADS:-1}" = 1 ] && echo --hide-light-heads || true )
SEED="${SEED:-0}"
cargo build --release --quiet
BIN=target/release/endfuser
t0=$(date +%s)
if [ ! -f "$WORK/data/collect_summary.json" ]; then
  "$BIN" sim collect --out "$WORK/data" --routes "$ROUTES" --towns 12 --seed "$SEED" --seconds 200 --scenarios 2 --jobs 2 $HEADS_FLAG
fi
t1=$(date +%s)
"$BIN" train --data "$WORK/data" --out "$WORK/run" --preset lite --epochs "$EPOCHS" --batch-size 16 --noises-per-frame 4 \
  --libtorch-adamw --seed "$SEED" ${MINUTES:+--max-minutes "$MINUTES"} $( [ -f "$WORK/run/checkpoint.safetensors" ] && echo --resume )
t2=$(date +%s)
mkdir -p weights
cp "$WORK/run/final.safetensors" weights/lite.safetensors
cp "$WORK/run/final.yaml" weights/lite.yaml
[ -f "$WORK/run/curves.png" ] && cp "$WORK/run/curves.png" weights/lite_curves.png
cp "$WORK/run/metrics.jsonl" weights/lite_metrics.jsonl
python3 - "$WORK" $((t1 - t0)) $((t2 - t1)) <<'PY'
import json, sys
work, collect_s, train_s = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
rows = [json.loads(l) for l in open(f"{work}/run/metrics.jsonl")]
val = [r for r in rows if r["kind"] == "val"]
json.dump({"collect_s": collect_s, "train_s": train_s, "epochs": len(val), "last_val": val[-1] if val else None},
          open("weights/lite_run.json", "w"), indent=2)
print(f"collect {collect_s/60:.1f} min, train {train_s/60:.1f} min, {len(val)} epochs; last validation: {val[-1]['val'] if val else None}")
PY
