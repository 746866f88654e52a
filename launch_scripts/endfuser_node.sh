#!/usr/bin/env bash
# Plain launcher for users without ROS 2 tooling:
#   ./launch_scripts/endfuser_node.sh [extra --ros-args ...]
# Runs the node with params/endfuser.yaml; anything after it is appended to --ros-args, e.g.
#   ./launch_scripts/endfuser_node.sh -p safety_lambda:=0.3 -r __ns:=/planning
# Honours ROS_DOMAIN_ID and ROS_AUTOMATIC_DISCOVERY_RANGE / ROS_LOCALHOST_ONLY.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
[ -x target/release/endfuser_node ] || ./launch_scripts/setup.sh
export ROS_DISTRO="${ROS_DISTRO:-jazzy}"
export RUST_LOG="${RUST_LOG:-info,rustdds=warn}"
exec target/release/endfuser_node --ros-args --params-file params/endfuser.yaml "$@"
