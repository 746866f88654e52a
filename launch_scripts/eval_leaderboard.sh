#!/usr/bin/env bash
# Score the privileged agents, the shipped models and another model on the held-out `test` set and the
# Longest6-like `long` set under the leaderboard-1.0 rules (docs/simulator.md), the models with the sampling seeds in
# SEEDS (default 0 1 2) and Table 1's no-rule protocol (no safety rule, 10 Hz planning, two routes in parallel): the
# default weights/lite_lamps in the default world, the first model weights/lite in the world without lamps it was
# trained in. Writes results/leaderboard/<stem>_<set>_seed<S>.json.
#
#   launch_scripts/eval_leaderboard.sh [OTHER_WEIGHTS]   (scored as the stem `other`)
# 20–110 min per model run on a 2-core CPU. Finished runs are skipped and each run keeps its finished routes in
# runs/leaderboard_routes/, so the script can be stopped and rerun to go on (clear that folder after changing code).
# On a cluster, each run's routes can be sharded instead (`sim eval --shard K/N`, `sim merge`; docs/simulator.md).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
[ -x target/release/endfuser ] || ./launch_scripts/setup.sh
BIN=target/release/endfuser
OUT=results/leaderboard
mkdir -p "$OUT"
for set in test long; do
  "$BIN" sim eval --agent expert --set "$set" --out "$OUT/expert_$set.json" > /dev/null
  "$BIN" sim eval --agent oracle --set "$set" --infer-every 2 --out "$OUT/oracle_$set.json" > /dev/null
done
run() { # name weights set seed [world args]
  [ -f "$OUT/$1_$3_seed$4.json" ] && return
  echo "== $1 on $3, seed $4"
  "$BIN" sim eval --agent model --weights "$2" --set "$3" --seed "$4" --jobs 2 --infer-every 2 --lambda none "${@:5}" \
    --route-dir "runs/leaderboard_routes/$1_$3_seed$4" --out "$OUT/$1_$3_seed$4.json" | tail -1
}
for seed in ${SEEDS:-0 1 2}; do
  for set in test long; do
    run lite_lamps weights/lite_lamps.safetensors "$set" "$seed"
    # The first model was trained in the world without lamps, Table 1's (see docs/experiments.md).
    run lite weights/lite.safetensors "$set" "$seed" --hide-light-heads
    if [ $# -ge 1 ]; then run other "$1" "$set" "$seed"; fi
  done
done
