#!/usr/bin/env python3
"""Whose fault a stutter is, measured: the node fed at 10 and 20 Hz (1 MB bgra8 images, 30k-point clouds, speed,
target) by four publishers in turn: rclpy publish-only, rclpy publishing and subscribing to the outputs through a
MultiThreadedExecutor (the usual harness), the project's Fast DDS C++ peer, and the Cyclone DDS harness of
tools/ros_peer.py. From the node's own diagnostics over each run: plan rate, frames superseded in the slot, camera
or LiDAR messages dropped unpaired, stale-plan brake ticks, sensor → output p50 / p95. A benchmark, not a test: run
it alone on the machine, in its own network namespace:

    unshare -n bash -c 'ip link set lo up && .venv/bin/python tools/bench_publishers.py --seconds 20'
"""
import argparse
import json
import os
import subprocess
import tempfile
import time
from pathlib import Path

import ros_peer as rp
from machine import cpu_label

ROS_ENV = rp.ROOT / "launch_scripts" / "ros_env.sh"
ENV = {**os.environ, **{k: v for k, v in rp.NODE_ENV.items() if v is not None}}  # loopback-only discovery


def counters(peer, t0, t1):
    """(first, last) diagnostics values within [t0, t1], inference and inputs merged, with their receive times."""
    rows = [(t, {**rp.diag_values(d, ": inference")[1], **rp.diag_values(d, ": inputs")[1]}) for t, d in peer.items("diagnostics") if t0 <= t <= t1]
    assert len(rows) >= 2, "fewer than two diagnostics in the window"
    return rows[0], rows[-1]


def run_publisher(kind, hz, seconds, peer):
    if kind == "Cyclone harness":
        with rp.Stream(peer, hz=hz):
            time.sleep(seconds)
        return {}
    if kind == "Fast DDS C++ peer":
        cmd = [str(rp.ROOT / "target" / "fastdds_peer" / "fastdds_peer"), "--hz", str(hz), "--seconds", str(seconds), "--no-params", "--large-seconds", "0"]
        subprocess.run(cmd, capture_output=True, text=True, timeout=seconds + 120, env=ENV)
        return {}
    sub = " --subscribe" if "subscribing" in kind else ""
    r = subprocess.run(["bash", "-c", f'source "{ROS_ENV}" && exec python "{rp.ROOT / "tools" / "rclpy_sensor_publisher.py"}" --hz {hz} --seconds {seconds}{sub}'],
                       capture_output=True, text=True, timeout=seconds + 120, env=ENV)
    lines = [line for line in r.stdout.splitlines() if line.startswith("{")]
    return json.loads(lines[-1]) if lines else {"error": r.stderr[-300:]}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--warmup", type=float, default=4.0, help="seconds at the start of each run left out")
    ap.add_argument("--json", default=str(rp.ROOT / "results" / "bench_publishers.json"))
    a = ap.parse_args()
    assert rp.in_own_netns(), "run me inside my own network namespace (see the docstring)"
    peer = rp.Peer(Path(tempfile.mkdtemp(prefix="bench_publishers_")))
    rows = []
    print(f"CPU: {cpu_label()}")
    print("| publisher | Hz | plans/s | superseded | unpaired | stale-plan brake ticks | sensor→output p50 / p95 ms | publish jitter p95 ms |")
    print("|---|---|---|---|---|---|---|---|")
    for hz in (10.0, 20.0):
        for kind in ("rclpy publish-only", "rclpy publishing and subscribing", "Fast DDS C++ peer", "Cyclone harness"):
            node, log = rp.start_node_ready(peer, "-p", f"weights:={rp.ROOT / 'weights' / 'lite_lamps.safetensors'}", "-p", f"expected_rate_hz:={hz}")
            try:
                t0 = time.monotonic()
                pub = run_publisher(kind, hz, a.seconds, peer)
                t1 = time.monotonic()
                time.sleep(1.2)
                (ta, first), (tb, last) = counters(peer, t0 + a.warmup, t1 + 1.1)
            finally:
                rp.stop_node(node)
            d = lambda k: int(last.get(k, 0)) - int(first.get(k, 0))  # noqa: E731
            row = {"publisher": kind, "hz": hz, "plans_per_s": d("frames_done") / (tb - ta), "superseded": d("stale_frame_drops"), "unpaired": d("sync_drops"),
                   "stale_plan_brake_ticks": d("brake_ticks_plan_stale"), "sensor_to_output_ms_p50": last.get("sensor_to_output_ms_p50"),
                   "sensor_to_output_ms_p95": last.get("sensor_to_output_ms_p95"), "publisher_report": pub, "window_s": tb - ta}
            rows.append(row)
            jit = pub.get("jitter_p95_ms")
            print(f"| {kind} | {hz:.0f} | {row['plans_per_s']:.1f} | {row['superseded']} | {row['unpaired']} | {row['stale_plan_brake_ticks']} | "
                  f"{row['sensor_to_output_ms_p50']} / {row['sensor_to_output_ms_p95']} | {'' if jit is None else f'{jit:.1f}'} |", flush=True)
    peer.running = False
    Path(a.json).write_text(json.dumps({"cpu": cpu_label(), "seconds": a.seconds, "rows": rows}, indent=1) + "\n")


if __name__ == "__main__":
    main()
