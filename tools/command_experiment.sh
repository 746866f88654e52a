#!/usr/bin/env bash
# The cheap first test of TF++'s driving command (docs/experiments.md): fine-tune trained weights on data whose
# target points sit at junction entries and exits, once with the command input (tools/add_command_input.py, zero
# columns to start) and once without as the control, then score both closed loop on the held-out set with junction
# targets. One seed; every step is skipped when its output exists, and the evaluations keep their finished routes,
# so a stopped run goes on where it was.
#
#   tools/command_experiment.sh [OUT]          (default runs/command_experiment)
#
# Sizes (environment): ROUTES=40 TOWNS=12 ROUTE_SECONDS=200 (the shipped recipe's collection), EVAL_FIRST=10 (the
# first pass of the evaluation), EVAL_ROUTES (default: the whole set), SEED=0, TRAIN_ARGS (extra `endfuser train`
# arguments). The start: START (default weights/lite.safetensors, with its sidecar) and HIDE_LIGHT_HEADS (1: the
# world without lamps the shipped weights were trained in; 0 for weights trained with lamps, such as lamps_ft2),
# for the collection and the evaluations alike. About 4 h on a 2-core CPU at the defaults: collection 22 min, each
# fine-tune 30 min, each evaluation of the whole set about 55 min.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
OUT=${1:-runs/command_experiment}
ROUTES=${ROUTES:-40} TOWNS=${TOWNS:-12} ROUTE_SECONDS=${ROUTE_SECONDS:-200} SEED=${SEED:-0} EVAL_FIRST=${EVAL_FIRST:-10}
START=${START:-weights/lite.safetensors}
HEADS_FLAG=$( [ "${HIDE_LIGHT_HEADS:-1}" = 1 ] && echo --hide-light-heads || true )
BIN=target/release/endfuser
[ -x "$BIN" ] || ./launch_scripts/setup.sh
mkdir -p "$OUT"
if [ ! -f "$OUT/data/collect_summary.json" ]; then
  "$BIN" sim collect --out "$OUT/data" --routes "$ROUTES" --towns "$TOWNS" --seed 0 --seconds "$ROUTE_SECONDS" --scenarios 2 \
    --jobs 2 $HEADS_FLAG --route-targets junctions
fi
[ -f "$OUT/start_command.safetensors" ] || .venv/bin/python tools/add_command_input.py "$START" "$OUT/start_command.safetensors"
for arm in command control; do
  start=$START
  [ "$arm" = command ] && start="$OUT/start_command.safetensors"
  # shellcheck disable=SC2086
  [ -f "$OUT/ft_$arm/final.safetensors" ] || launch_scripts/finetune.sh "$start" "$OUT/data" "$OUT/ft_$arm" ${TRAIN_ARGS:-}
done
# Both arms on the first EVAL_FIRST routes, then both on the whole set (the routes already driven are reused), so a
# run stopped in between still has the two arms on the same routes.
eval_arm() { # arm out [sim eval args]
  [ -f "$2" ] && return
  "$BIN" sim eval --agent model --weights "$OUT/ft_$1/final.safetensors" --seed "$SEED" --jobs 2 --infer-every 2 --lambda none \
    $HEADS_FLAG --route-targets junctions --route-dir "$OUT/routes_$1" --out "$2" \
    --uncertainty-log "${2%.json}.csv" "${@:3}" | tail -1
}
for arm in command control; do eval_arm "$arm" "$OUT/eval_${arm}_first$EVAL_FIRST.json" --routes "$EVAL_FIRST"; done
for arm in command control; do eval_arm "$arm" "$OUT/eval_$arm.json" ${EVAL_ROUTES:+--routes "$EVAL_ROUTES"}; done
