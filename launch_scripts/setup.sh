#!/usr/bin/env bash
# Idempotent setup: project venv with torch==2.11.0 (PyPI), Python test deps, ROS 2 Jazzy wheels with msg/ built
# (launch_scripts/setup_ros.sh), and the release binary.
# Honours LIBTORCH (your own libtorch) instead of the venv's torch. Re-running skips what is already done.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
TORCH_VERSION=2.11.0

if [ ! -x .venv/bin/python ]; then
  echo "[setup] creating .venv"
  python3 -m venv .venv
fi
if ! .venv/bin/python -c "import torch,sys; sys.exit(0 if torch.__version__.split('+')[0]=='$TORCH_VERSION' else 1)" 2>/dev/null; then
  echo "[setup] installing torch==$TORCH_VERSION from PyPI (several GB with its CUDA libraries)"
  .venv/bin/pip install --quiet "torch==$TORCH_VERSION"
fi
# Python deps of the tests (the independent implementations they compare against), the PyTorch trainer
# (endfuser_torch/), the analysis tools in tools/ and
# the Cyclone DDS peer (tools/ros_peer.py) that the demo, the benchmarks and the interop tests share.
if ! .venv/bin/python -c "import numpy, safetensors, timm, scipy, pytest, cyclonedds, rosbags, mcap, laspy, lazrs, jpeglib, matplotlib, tqdm, yaml" 2>/dev/null; then
  echo "[setup] installing Python test deps"
  .venv/bin/pip install --quiet -r tests/python/requirements.txt
fi

# System tools the DDS tests need to make their own network namespace (unshare: util-linux, ip: iproute2).
if ! command -v unshare >/dev/null || ! command -v ip >/dev/null; then
  echo "[setup] installing iproute2 util-linux"
  apt-get update -qq && apt-get install -y -qq iproute2 util-linux >/dev/null
fi

# Fast DDS (the DDS of ROS 2's default RMW) and its code generator, for the peer of tests/interop/test_fastdds.py.
if ! command -v fastddsgen >/dev/null || ! command -v cmake >/dev/null || ! command -v g++ >/dev/null \
   || [ ! -e /usr/include/fastdds/dds/domain/DomainParticipant.hpp ]; then
  echo "[setup] installing libfastrtps-dev fastddsgen cmake g++"
  apt-get update -qq && apt-get install -y -qq libfastrtps-dev fastddsgen cmake g++ >/dev/null
fi
# rclpy and the ROS 2 Jazzy message packages from PyPI into .venv, and msg/ built into target/ros_msgs/ (after the
# apt-get above: it needs cmake and g++), for the rclpy tests and users (launch_scripts/ros_env.sh).
launch_scripts/setup_ros.sh
echo "[setup] building the Fast DDS peer (target/fastdds_peer/)"
tests/interop/fastdds/build.sh >/dev/null

source launch_scripts/env.sh
echo "[setup] cargo build --release"
cargo build --release --locked 2>&1 | grep -v "^\s*Compiling\|^\s*Fresh" || true
test -x target/release/endfuser
echo "[setup] ok: target/release/endfuser"
