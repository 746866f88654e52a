#!/usr/bin/env python3
"""Message loss between the node and a Cyclone DDS peer (tools/ros_peer.py): 1 MB bgra8 camera images and 30k-point
clouds at 20 Hz for a while, then what the node counted against what was sent, and the outputs the peer got.
The Fast DDS counterpart is tests/interop/test_fastdds.py, which prints the same figures.

    unshare -n bash -c 'ip link set lo up && .venv/bin/python tools/cyclone_loss.py [SECONDS]'
"""
import tempfile
import time
from pathlib import Path

import ros_peer as rp
from cli import positional


def main(seconds=12.0):
    assert rp.in_own_netns(), "run it in its own network namespace (see the docstring)"
    with tempfile.TemporaryDirectory() as tmp:
        peer = rp.Peer(Path(tmp))
        node, log = rp.start_node_ready(peer, "-p", "init_random_preset:=lite", "-p", "torch_threads:=1", "-p", "expected_rate_hz:=20.0")
        try:
            before = rp.latest_diag(peer, ": inputs")[1]
            t0 = time.monotonic()
            with rp.Stream(peer, hz=20.0) as s:
                time.sleep(seconds)
            time.sleep(1.5)  # the last frames in flight, and one more diagnostics
            after = rp.latest_diag(peer, ": inputs")[1]
            sent = len(s.sent)
            got = {k: len(peer.take(k, t0)) for k in ("candidates", "control", "cmd_vel", "speed_variance", "diagnostics")}
        finally:
            rp.stop_node(node)
            peer.running = False
    for k in ("camera", "lidar"):
        n = int(after[f"{k}_msgs"]) - int(before[f"{k}_msgs"])
        print(f"{k}: sent {sent}, received by the node {n}, loss {100 * (1 - n / sent):.1f} %")
    print("outputs received by the peer:", got)


if __name__ == "__main__":
    argv = positional(__doc__, 0, 1)
    main(float(argv[0]) if argv else 12.0)
