#!/usr/bin/env bash
# Demo: 1. plan one frame of the generated test scene with `endfuser infer` and summarise the result;
#       2. run the ROS 2 node against a Cyclone DDS peer that replays a rosbag2 of sensor streams.
# Uses the shipped weights/lite_lamps.safetensors (trained on the synthetic world); without that file it runs the lite
# preset with UNTRAINED (seeded) weights and says so: the numbers then show the machinery, not a driving policy.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
[ -x target/release/endfuser ] && [ -x target/release/endfuser_node ] && .venv/bin/python -c "import cyclonedds, rosbags" 2>/dev/null \
  || ./launch_scripts/setup.sh
BIN=target/release/endfuser
OUT=results/demo
mkdir -p "$OUT"
"$BIN" scene --out-dir "$OUT"
if [ -f weights/lite_lamps.safetensors ]; then MODEL=(--weights weights/lite_lamps.safetensors); else MODEL=(--init-random lite); fi
"$BIN" infer "${MODEL[@]}" --image "$OUT/camera.png" --points "$OUT/lidar.bin" --target 30,0 --speed 4.0 \
  --candidates 128 --steps 2 --seed 0 -o "$OUT/plan.json"
python3 - "$OUT/plan.json" <<'PY'
import json, sys
p = json.load(open(sys.argv[1]))
u = p["uncertainty"]
print(f"weights: {p['weights']}")
print(f"{p['num_candidates']} candidates, {p['ddim_steps']} DDIM steps; frame: {p['frame']}")
print(f"speed variance {u['speed_var']:.3f} (lambda {p['lambda']}), yaw variance {u['yaw_var']:.2f} deg^2, "
      f"speed modes {u['speed_modes']}, entropy {u['speed_entropy']:.2f} nats")
print(f"selected #{p['selected_index']}: planned {p['planned_speed']:.2f} m/s -> desired {p['desired_speed']:.2f} m/s"
      f" (safety brake: {p['safety_brake']})")
c = p["control"]; t = p["twist"]
print(f"control: steer {c['steer']:+.3f} throttle {c['throttle']:.3f} brake {c['brake']:.0f}; "
      f"twist: v {t['linear_x']:.2f} m/s, w {t['angular_z']:+.3f} rad/s")
print("timing ms:", {k: round(v, 1) for k, v in p["timing_ms"].items()})
print(f"full JSON: {sys.argv[1]}")
PY

# 2. The node as a ROS 2 graph sees it, in its own network namespace (DDS never touches the host network).
echo
echo "== endfuser_node with a Cyclone DDS peer replaying a rosbag2 (own network namespace)"
if unshare -n true 2>/dev/null; then
  unshare -n bash -c 'ip link set lo up && "$0" launch_scripts/demo_node.py' "$ROOT/.venv/bin/python"
else
  echo "(skipped: creating a network namespace needs root; see launch_scripts/demo_node.py)"
fi
