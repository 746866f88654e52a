#!/usr/bin/env bash
# The paper's Table 1 in the synthetic world: the shipped lite model on the held-out evaluation routes (towns
# 100-103) with no rule, the safety rule at λ = 0.3 and 0.4, and the naïve speed reduction of Fig. 4 (1 km/h),
# each REPS times with different sampling seeds (and, beyond the paper, no rule with the medoid candidate instead of
# a random one); then the Markdown table, the uncertainty map and the gallery.
# One repetition of one configuration takes about 9-12.5 minutes on 2 cores with the shipped model (inference at
# 10 Hz, 2 routes in parallel; per inference frame ~27 ms camera rendering + ~35 ms pipeline, ~3.5 ms LiDAR per
# tick), more when a route runs to its timeout or the CPU is shared. A repetition is deterministic: the same seed
# gives the same drives (the sampling noise comes from each route's own generator).
# Repetitions can also be added later, one sampling seed at a time: SEED=1 launch_scripts/eval_ablation.sh 1 none
# writes results/eval_lite_seed1.json (and so on per configuration), and tools/ablation_table.py pools every repetition
# it finds for a row.
# The Table 1 in the README was measured in the world the shipped weights were trained in, where the traffic lights
# show no lamps; HIDE_LIGHT_HEADS=1 evaluates in that world (`sim eval --hide-light-heads`: the lights still govern
# traffic, only the sensors lose the lamps); the default is the world with lamps.
# Usage: [SEED=n] [BIN=path] [HIDE_LIGHT_HEADS=1] launch_scripts/eval_ablation.sh [reps] [configs...]
#        configs ⊆ {none, l0.3, l0.4, naive1, medoid}
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
cd "$ROOT"
source launch_scripts/env.sh
REPS="${1:-3}"
shift || true
CONFIGS=("${@:-none l0.3 l0.4 naive1}")
read -r -a CONFIGS <<< "${CONFIGS[*]}"
BIN="${BIN:-target/release/endfuser}"
SEED="${SEED:-0}"
WORLD=()
[ "${HIDE_LIGHT_HEADS:-0}" = 1 ] && WORLD=(--hide-light-heads)
mkdir -p results
for c in "${CONFIGS[@]}"; do
  case "$c" in
    none) args=(--lambda none); out=results/eval_lite.json; extra=(--uncertainty-log results/uncertainty.csv --gallery results/gallery.json) ;;
    l0.3) args=(--lambda 0.3); out=results/eval_lite_lambda0.3.json; extra=() ;;
    l0.4) args=(--lambda 0.4); out=results/eval_lite_lambda0.4.json; extra=() ;;
    naive1) args=(--lambda none --naive-kmh 1.0); out=results/eval_lite_naive1kmh.json; extra=() ;;
    medoid) args=(--lambda none --selection medoid); out=results/eval_lite_medoid.json; extra=() ;;
    *) echo "unknown config $c" >&2; exit 2 ;;
  esac
  if [ "$SEED" != 0 ]; then
    out="${out%.json}_seed$SEED.json"
    extra=()
  fi
  "$BIN" sim eval --agent model --weights weights/lite.safetensors --reps "$REPS" --seed "$SEED" --jobs 2 --infer-every 2 "${WORLD[@]}" "${args[@]}" --out "$out" "${extra[@]}"
done
.venv/bin/python tools/ablation_table.py results/ablation.md
if [ -f results/uncertainty.csv ]; then
  .venv/bin/python tools/uncertainty_map.py results/uncertainty.csv results/uncertainty_map.png results/uncertainty_summary.json
  .venv/bin/python tools/gallery.py results/gallery.json results/gallery.png 6
  .venv/bin/python tools/spike_categories.py results/uncertainty.csv results/spike_categories
fi
