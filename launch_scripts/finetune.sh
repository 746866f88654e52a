#!/usr/bin/env bash
# Fine-tune trained weights with the schedule of the fine-tuning experiments (docs/experiments.md): the run starts at epoch 7 of the shipped recipe's
# 10 (2 epochs at 3e-4, then 1 at 3e-5 from --lr-milestones 9), AdamW's moments fresh.
#
#   launch_scripts/finetune.sh WEIGHTS.safetensors DATA OUT [endfuser train args...]
#   e.g. launch_scripts/finetune.sh weights/lite.safetensors runs/wide/data runs/turns/ft --oversample-turns 2
#
# OUT/final.safetensors is the result. Extra args go to `endfuser train` after the recipe's own. Run again on the same
# OUT, it resumes the run there.
set -euo pipefail
[ $# -ge 3 ] || { sed -n 2,9p "$0"; exit 2; }
weights=$1 data=$2 out=$3
shift 3
here=$(cd "$(dirname "$0")/.." && pwd)
source "$here/launch_scripts/env.sh"
yaml=${weights%.safetensors}.yaml
[ -f "$weights" ] || { echo "no weights file $weights" >&2; exit 1; }
[ -f "$yaml" ] || { echo "no config $yaml next to $weights" >&2; exit 1; }
if [ -e "$out/checkpoint.safetensors" ]; then
  # A stopped fine-tune goes on from its last checkpoint; WEIGHTS only seeded it.
  echo "$out already holds a run: resuming it ($weights is not read again)" >&2
else
  mkdir -p "$out"
  cp "$weights" "$out/checkpoint.safetensors"
  cp "$yaml" "$out/checkpoint.yaml"
  echo '{"epoch": 7, "step": 0, "wall_s": 0.0}' > "$out/state.json"
fi
exec "$here/target/release/endfuser" train --data "$data" --out "$out" --preset lite --epochs 10 --batch-size 16 \
  --noises-per-frame 4 --seed 0 --lr-milestones 9 --resume "$@"
