#!/usr/bin/env bash
# Every test: setup (idempotent), Rust unit + integration tests in the release profile (one build), the Python
# parity tests against an independent PyTorch implementation, the analysis tools' tests, then the ROS 2 interop
# tests in their own network namespace.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
./launch_scripts/setup.sh
source launch_scripts/env.sh
echo "[test] cargo test --release"
cargo test --release --locked
echo "[test] python tests: parity, TF++ converter, loader, PyTorch trainer, dataset readers"
(cd tests/python && "$ROOT/.venv/bin/python" -m pytest -q -s)
echo "[test] analysis tools tests"
(cd tools/tests && "$ROOT/.venv/bin/python" -m pytest -q -s)
echo "[test] ROS 2 interop tests (Cyclone DDS, Fast DDS, rclpy, rosbags) in their own network namespace"
unshare -n bash -c 'ip link set lo up && cd tests/interop && "$0" -m pytest -q -s' "$ROOT/.venv/bin/python"
echo "[test] all passed"
