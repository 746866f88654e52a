#!/usr/bin/env python3
"""The replay harness's own pace: a 15 s MCAP of 10 Hz sensor streams (1 MB bgra8 images, 30k-point clouds, speed,
target; ros_peer.make_bag) replayed into the node by launch_scripts/replay_bag.py at --rate 1 and 2 (10 and 20 Hz
frames) while it records the outputs; prints the harness's summary for each. Run it alone on the machine, inside
its own network namespace:

    unshare -n bash -c 'ip link set lo up && .venv/bin/python tools/replay_pace.py'
"""
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import ros_peer as rp  # noqa: E402


def main():
    tmp = Path(tempfile.mkdtemp(prefix="replay_pace_"))
    peer = rp.Peer(tmp)
    bag = tmp / "bag"
    rp.make_bag(peer.ts, bag, 15.0, time.time_ns())
    print(open("/proc/cpuinfo").read().split("model name")[1].split("\n")[0].strip(": \t"))
    try:
        for rate in (1.0, 2.0):
            node, _ = rp.start_node_ready(peer, "-p", f"weights:={rp.ROOT / 'weights' / 'lite_lamps.safetensors'}", "-p", f"expected_rate_hz:={10 * rate}")
            try:
                r = subprocess.run(["bash", "-c", f'source "{rp.ROOT}/launch_scripts/ros_env.sh" && exec python "{rp.ROOT}/launch_scripts/replay_bag.py" '
                                    f'"{bag}" --rate {rate} --record "{tmp / f"out{rate}"}"'], capture_output=True, text=True, timeout=300)
            finally:
                rp.stop_node(node)
            print(f"== {10 * rate:.0f} Hz frames ==")
            print("\n".join(r.stdout.strip().splitlines()[-5:]))
    finally:
        peer.running = False
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
