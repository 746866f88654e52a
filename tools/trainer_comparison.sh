#!/usr/bin/env bash
# The PyTorch trainer against the (removed) Rust one on the lite recipe: the same data (the lite collection),
# the same budget (7 epochs, global batch 16, 4 noises per frame, seed 0), scored closed loop on the held-out set
# with the two sampling seeds and the protocol of the shipped weights' rows in results/leaderboard/ (leaderboard
# rules, no safety rule, 10 Hz planning, the world without lamps), then printed side by side with those rows (the Rust
# trainer's, committed).
#
#   tools/trainer_comparison.sh [OUT]          (default runs/trainer_comparison)
#
# Environment: DATA (default runs/train_lite/data; collected with the lite command when missing), PROCS (2:
# torchrun processes, gloo), WORKERS (2 loader processes per process), SEEDS (the sampling seeds to score, "0 1");
# for a smoke run, EPOCHS (7), EVAL_ROUTES (default: the whole set) and TRAIN_ARGS (extra `endfuser_torch.train`
# arguments). Every step is skipped when its output exists and the training resumes from its last checkpoint, so a
# stopped run goes on where it was; the data is collected only while the training still needs it, and its summary is
# kept in OUT. 1 h 40 min on the project's 2-core CPU: collection 8 min, training 38 min, evaluations 25 and 26 min.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
OUT=${1:-runs/trainer_comparison}
DATA=${DATA:-runs/train_lite/data} PROCS=${PROCS:-2} WORKERS=${WORKERS:-2} EPOCHS=${EPOCHS:-7} SEEDS=${SEEDS:-0 1}
BIN=target/release/endfuser
[ -x "$BIN" ] || ./launch_scripts/setup.sh
source launch_scripts/env.sh
mkdir -p "$OUT"
if [ ! -f "$OUT/torch/final.safetensors" ]; then
  if [ ! -f "$DATA/collect_summary.json" ]; then
    "$BIN" sim collect --out "$DATA" --routes 40 --towns 12 --seed 0 --seconds 200 --scenarios 2 --jobs 2 --hide-light-heads
  fi
  cp "$DATA/collect_summary.json" "$OUT/collect_summary.json"
  resume=$( [ -f "$OUT/torch/checkpoint.pt" ] && echo --resume || true )
  # shellcheck disable=SC2086
  .venv/bin/torchrun --standalone --nproc_per_node="$PROCS" -m endfuser_torch.train --data "$DATA" --out "$OUT/torch" \
    --preset lite --epochs "$EPOCHS" --batch-size 16 --noises-per-frame 4 --seed 0 --workers "$WORKERS" --threads 1 \
    --checkpoint-every 100 $resume ${TRAIN_ARGS:-}
fi
for seed in $SEEDS; do
  [ -f "$OUT/torch_test_seed$seed.json" ] && continue
  "$BIN" sim eval --agent model --weights "$OUT/torch/final.safetensors" --set test --seed "$seed" --jobs 2 --infer-every 2 \
    --lambda none --hide-light-heads ${EVAL_ROUTES:+--routes "$EVAL_ROUTES"} --route-dir "$OUT/routes_seed$seed" \
    --out "$OUT/torch_test_seed$seed.json" | tail -1
done
.venv/bin/python - "$OUT" <<'PY'
import json, statistics, sys
from pathlib import Path
out = Path(sys.argv[1])
summary = out / "collect_summary.json"
if summary.exists():
    routes = json.loads(summary.read_text())
    print(f"data: {sum(r['frames'] for r in routes)} frames, expert DS {statistics.mean(r['driving_score'] for r in routes):.1f} "
          "(the shipped weights' collection: 15125 frames, expert DS 97.8)")
sys.path.insert(0, "tools")
from leaderboard_table import per_km, scores  # the README leaderboard's cells: mean ± std over the seeds
rows = {"Rust (`endfuser train`, shipped weights)": [Path(f"results/leaderboard/lite_test_seed{s}.json") for s in (0, 1)],
        "PyTorch (`endfuser_torch.train`)": [out / f"torch_test_seed{s}.json" for s in (0, 1)]}
print("| trainer | DS / RC / IS (seeds) | DS per seed | veh / static / red / timeouts per km |\n|---|---|---|---|")
for name, files in rows.items():
    per_seed = ", ".join(f"{json.loads(f.read_text())['driving_score']:.1f}" for f in files if f.exists())
    print(f"| {name} | {scores(files)} | {per_seed} | {per_km(files)} |")
PY
