#!/usr/bin/env bash
# Fuzz every peer-facing input (Image, PointCloud2, Odometry, Path, PointStamped, Clock) for --seconds per target
# (default 600), two targets at a time, and print executions and crashes. Writes results/fuzz_inputs.json.
#   tools/fuzz_inputs.sh [--seconds 600] [--jobs 2]
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
./launch_scripts/setup.sh >/dev/null
source launch_scripts/env.sh
cargo build --release --locked --quiet --examples
exec ./target/release/examples/fuzz_inputs --json results/fuzz_inputs.json "$@"
