#!/usr/bin/env bash
# Fingerprint of the project's seeded behaviour, to show that a refactor changes nothing:
#   1. `endfuser infer` JSON on the generated demo scene (timings removed),
#   2. `sim eval --agent expert` on the held-out set (wall time removed),
#   3. a small `sim collect` dataset (every file),
#   4. a 2-epoch endfuser_torch.train run on that dataset, one process (weights, metrics without wall times).
# Usage: tools/behaviour_check.sh [BIN] [OUT_DIR]; prints one sha256 per artefact and writes OUT_DIR/fingerprint.txt.
# Compare two builds with `diff a/fingerprint.txt b/fingerprint.txt`.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
BIN="$(realpath "${1:-$ROOT/target/release/endfuser}")"
OUT="$(realpath -m "${2:-$ROOT/target/behaviour_check}")"
PY="$ROOT/.venv/bin/python"
rm -rf "$OUT" && mkdir -p "$OUT"
cd "$ROOT"
strip_keys() { "$PY" -c '
import json, sys
def strip(v, keys):
    if isinstance(v, dict):
        return {k: strip(x, keys) for k, x in v.items() if k not in keys}
    if isinstance(v, list):
        return [strip(x, keys) for x in v]
    return v
keys = set(sys.argv[2].split(","))
path = sys.argv[1]
if path.endswith(".jsonl"):
    for line in open(path):
        print(json.dumps(strip(json.loads(line), keys), sort_keys=True))
else:
    print(json.dumps(strip(json.load(open(path)), keys), sort_keys=True, indent=1))
' "$1" "$2"; }
export RUST_LOG=warn
"$BIN" scene --out-dir "$OUT/scene" >/dev/null
"$BIN" infer --weights weights/lite.safetensors --image "$OUT/scene/camera.png" --points "$OUT/scene/lidar.bin" \
  --target 30,0 --speed 4.0 --candidates 128 --steps 2 --seed 0 -o "$OUT/infer.json"
"$BIN" sim eval --agent expert --set test --out "$OUT/eval_expert.json" >/dev/null
"$BIN" sim collect --out "$OUT/data" --routes 4 --towns 2 --seconds 20 --seed 3 --jobs 2 >/dev/null 2>&1
"$PY" -m endfuser_torch.train --data "$OUT/data" --out "$OUT/run" --epochs 2 --batch-size 8 --val-frames 16 --seed 0 --threads 2 \
  --all-routes --workers 0 --no-export >/dev/null 2>&1
"$PY" -c 'import sys, torch; from safetensors.torch import save_file
save_file({k: v.contiguous() for k, v in torch.load(sys.argv[1], weights_only=True)["model"].items()}, sys.argv[2])' "$OUT/run/checkpoint.pt" "$OUT/run/final.safetensors"
{
  echo "infer $(strip_keys "$OUT/infer.json" timing_ms | sha256sum | cut -c1-16)"
  echo "eval_expert $(strip_keys "$OUT/eval_expert.json" wall_s | sha256sum | cut -c1-16)"
  echo "eval_expert_md $(grep -v -i 'wall\|took' "$OUT/eval_expert.md" | sha256sum | cut -c1-16)"
  echo "collect $(cd "$OUT/data" && find . -type f | LC_ALL=C sort | xargs sha256sum | sha256sum | cut -c1-16) ($(find "$OUT/data" -type f | wc -l) files)"
  echo "train_weights $(sha256sum < "$OUT/run/final.safetensors" | cut -c1-16)"
  echo "train_metrics $(strip_keys "$OUT/run/metrics.jsonl" wall_s,samples_per_s | sha256sum | cut -c1-16)"
} | tee "$OUT/fingerprint.txt"
