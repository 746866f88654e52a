#!/usr/bin/env bash
# The cheap test of a design change (docs/experiments.md): fine-tune trained weights on data whose target points sit
# at junction entries and exits, once per arm, then score every arm closed loop on the held-out set with junction
# targets. The arms:
#   control      the start weights as they are
#   command      TF++'s driving-command input (tools/add_command_input.py, zero columns to start)
#   bev          TF++'s BEV semantic head (tools/add_bev_head.py), trained with --bev-semantic-balance $BEV_BALANCE
#   command_bev  both
# Every step is skipped when its output exists, and the evaluations keep their finished routes, so a stopped run goes
# on where it was, and an arm added later reuses the collection and the arms already trained.
#
#   tools/design_experiment.sh [OUT]          (default runs/design_experiment)
#
# Environment: ARMS (default "command control"), BEV_BALANCE=0.5, ROUTES=40 TOWNS=12 ROUTE_SECONDS=200 (the shipped
# recipe's collection), EVAL_FIRST=10 (the first pass of the evaluation), EVAL_ROUTES (default: the whole set),
# SEED=0 (the evaluation's; files of other seeds end in _seedN), TRAIN_ARGS (extra endfuser_torch.train arguments for
# every arm). The start: START (default weights/lite.safetensors, with its sidecar) and HIDE_LIGHT_HEADS (1: the
# world without lamps the shipped weights were trained in; 0 for weights trained with lamps, such as lamps_ft2), for
# the collection and the evaluations alike. Measured on a 2-core CPU from lamps_ft2: collection 12 min, a fine-tune
# 24 min (a bev arm 30), an evaluation 12.5 min per 10 routes (longer for a model that stands more).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
OUT=${1:-runs/design_experiment}
ARMS=${ARMS:-command control} BEV_BALANCE=${BEV_BALANCE:-0.5}
ROUTES=${ROUTES:-40} TOWNS=${TOWNS:-12} ROUTE_SECONDS=${ROUTE_SECONDS:-200} SEED=${SEED:-0} EVAL_FIRST=${EVAL_FIRST:-10}
START=${START:-weights/lite.safetensors}
HEADS_FLAG=$( [ "${HIDE_LIGHT_HEADS:-1}" = 1 ] && echo --hide-light-heads || true )
SUFFIX=$( [ "$SEED" = 0 ] || echo "_seed$SEED" )
BIN=target/release/endfuser
PY=.venv/bin/python
[ -x "$BIN" ] || ./launch_scripts/setup.sh
for arm in $ARMS; do
  case $arm in control|command|bev|command_bev) ;; *) echo "unknown arm $arm (have control command bev command_bev)" >&2; exit 2 ;; esac
done
mkdir -p "$OUT"
if [ ! -f "$OUT/data/collect_summary.json" ]; then
  "$BIN" sim collect --out "$OUT/data" --routes "$ROUTES" --towns "$TOWNS" --seed 0 --seconds "$ROUTE_SECONDS" --scenarios 2 \
    --jobs 2 $HEADS_FLAG --route-targets junctions
fi
start_of() { # arm -> the arm's start weights, made on first use
  case $1 in
    control) echo "$START" ;;
    command) [ -f "$OUT/start_command.safetensors" ] || $PY tools/add_command_input.py "$START" "$OUT/start_command.safetensors" >&2
             echo "$OUT/start_command.safetensors" ;;
    bev) [ -f "$OUT/start_bev.safetensors" ] || $PY tools/add_bev_head.py "$START" "$OUT/start_bev.safetensors" >&2
         echo "$OUT/start_bev.safetensors" ;;
    command_bev) [ -f "$OUT/start_command_bev.safetensors" ] \
                   || $PY tools/add_bev_head.py "$(start_of command)" "$OUT/start_command_bev.safetensors" >&2
                 echo "$OUT/start_command_bev.safetensors" ;;
  esac
}
for arm in $ARMS; do
  [ -f "$OUT/ft_$arm/final.safetensors" ] && continue
  extra=()
  case $arm in *bev) extra=(--bev-semantic-balance "$BEV_BALANCE") ;; esac
  # shellcheck disable=SC2086
  launch_scripts/finetune.sh "$(start_of "$arm")" "$OUT/data" "$OUT/ft_$arm" "${extra[@]}" ${TRAIN_ARGS:-}
done
# Every arm on the first EVAL_FIRST routes, then every arm on the whole set (the routes already driven are reused), so
# a run stopped in between still has all arms on the same routes.
eval_arm() { # arm out [sim eval args]
  [ -f "$2" ] && return
  "$BIN" sim eval --agent model --weights "$OUT/ft_$1/final.safetensors" --seed "$SEED" --jobs 2 --infer-every 2 --lambda none \
    $HEADS_FLAG --route-targets junctions --route-dir "$OUT/routes_$1$SUFFIX" --out "$2" \
    --uncertainty-log "${2%.json}.csv" "${@:3}" | tail -1
}
for arm in $ARMS; do eval_arm "$arm" "$OUT/eval_${arm}_first$EVAL_FIRST$SUFFIX.json" --routes "$EVAL_FIRST"; done
for arm in $ARMS; do eval_arm "$arm" "$OUT/eval_$arm$SUFFIX.json" ${EVAL_ROUTES:+--routes "$EVAL_ROUTES"}; done
