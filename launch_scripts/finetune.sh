#!/usr/bin/env bash
# Fine-tune trained weights with the recipe's schedule (endfuser_torch.recipe, docs/experiments.md): 2 epochs at
# 3e-4, then 1 at 3e-5 (--lr-milestones 2), AdamW's moments fresh, on endfuser_torch.train (2 processes on a CPU).
#
#   launch_scripts/finetune.sh WEIGHTS.safetensors DATA OUT [endfuser_torch.train args...]
#   e.g. launch_scripts/finetune.sh weights/lite.safetensors runs/wide/data runs/turns/ft --oversample-turns 2
#
# OUT/final.safetensors is the result (parity-gated export). Extra args go to the trainer after the recipe's own
# (a second `--data DIR ...` adds roots). Run again on the same OUT, it resumes the run there. PROCS (default 2) sets
# the processes, DEVICE (cpu) the device.
set -euo pipefail
[ $# -ge 3 ] || { sed -n 2,10p "$0"; exit 2; }
weights=$1 data=$2 out=$3
shift 3
here=$(cd "$(dirname "$0")/.." && pwd)
source "$here/launch_scripts/env.sh"
[ -f "$weights" ] || { echo "no weights file $weights" >&2; exit 1; }
[ -f "${weights%.safetensors}.yaml" ] || { echo "no config ${weights%.safetensors}.yaml next to $weights" >&2; exit 1; }
resume=$( [ -f "$out/checkpoint.pt" ] && echo --resume || true )
procs=${PROCS:-2}
cd "$here"
exec "$here/.venv/bin/torchrun" --standalone --nproc_per_node="$procs" -m endfuser_torch.train --init "$weights" --data "$data" \
  --out "$out" --epochs 3 --lr-milestones 2 --batch-size 16 --noises-per-frame 4 --seed 0 --workers 2 --threads 1 \
  --device "${DEVICE:-cpu}" --checkpoint-every 100 $resume "$@"
