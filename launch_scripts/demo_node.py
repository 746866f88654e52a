"""Demo of the node as other ROS 2 stacks see it: start endfuser_node, replay a 5 s rosbag2 (MCAP) of
carla-ros-bridge-shaped sensor streams into it from a Cyclone DDS peer, and summarise what comes back.
Run inside its own network namespace (launch_scripts/demo.sh does that); the peer side is tools/ros_peer.py."""
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
import ros_peer as rp  # noqa: E402

assert rp.in_own_netns(), "run me inside my own network namespace (launch_scripts/demo.sh)"
tmp = Path(tempfile.mkdtemp(prefix="endfuser_demo_"))
peer = rp.Peer(tmp)
weights = rp.ROOT / "weights" / "lite_lamps.safetensors"
model = [] if weights.exists() else ["-p", "init_random_preset:=lite"]
node, log = rp.start_node("--params-file", str(rp.ROOT / "params" / "endfuser.yaml"), *model, "-p", "expected_rate_hz:=10.0")
deadline = time.monotonic() + 30
while not peer.take("diagnostics") and time.monotonic() < deadline:
    time.sleep(0.1)
bag = tmp / "sensors"
rp.make_bag(peer.ts, bag, 5.0, time.time_ns())
print(f"replaying {bag} (MCAP, 10 Hz camera + LiDAR + speed + target point) into the node ...")
t0 = time.monotonic()
sent = rp.replay(peer, bag)
time.sleep(0.5)
c = peer.take("candidates", t0)
ctl = peer.take("control", t0)
d = peer.take("diagnostics", t0)
rp.stop_node(node)
peer.running = False
if not weights.exists():
    print("weights/lite_lamps.safetensors not found: the node ran the lite preset with UNTRAINED seeded weights")
sv = np.array([x.speed_variance for x in c])
print(f"{len(c)} TrajectoryCandidates for {len(sent)} frames, N={c[-1].num_candidates}, {c[-1].ddim_steps} DDIM steps, "
      f"pipeline {np.median([x.inference_time_ms for x in c]):.1f} ms median")
print(f"speed variance: median {np.median(sv):.3f}, max {sv.max():.3f} (lambda {c[-1].safety_lambda:.2f}); "
      f"safety brake in {sum(x.safety_brake for x in c)} frames")
print(f"last control: throttle {ctl[-1].throttle:.2f} steer {ctl[-1].steer:+.3f} brake {ctl[-1].brake:.0f}")
for s in d[-1].status:
    print(f"diagnostics [{['OK', 'WARN', 'ERROR', 'STALE'][s.level]}] {s.name}: {s.message}")
