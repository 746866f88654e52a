#!/usr/bin/env bash
# Soak with faults (a benchmark, not a test): the node at 20 Hz for --minutes (default 30) under malformed bursts,
# LiDAR dropouts, planner stalls and parameter abuse, in its own network namespace. Writes results/soak_30min.{json,png}.
#   tools/soak.sh [--minutes 30] [--json F] [--png F]
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
./launch_scripts/setup.sh >/dev/null
source launch_scripts/env.sh
cargo build --release --locked --quiet --bins --examples
unshare -n bash -c 'ip link set lo up && exec "$0" tools/soak_node.py "$@"' "$ROOT/.venv/bin/python" "$@"
