#!/usr/bin/env python3
"""Replay a rosbag2 into the endfuser node with rclpy and record what the node publishes.

    source launch_scripts/ros_env.sh
    python launch_scripts/replay_bag.py BAG [--remap /from:=/to ...] [--rate 1.0] [--clock] [--record OUT_BAG]

- Reads MCAP (and sqlite3 where rosbags reads it) with rosbags, and publishes each message's serialized bytes as they
  are (rclpy takes bytes; nothing is decoded), at the bag's pace (`--rate` scales it). `--clock` also publishes the
  bag's time on /clock, for a node run with `use_sim_time:=true`.
- Publishing runs on this thread alone; the node's outputs are received raw (bytes, no Python message objects) by an
  executor on another thread, so that recording does not hold up the pace. The publish jitter (how late each message
  went out against its schedule) is measured and printed.
- `--record OUT_BAG` writes the outputs to a new rosbag2 (MCAP), stamped with their receive time.
- The node's own outputs in a bag (the segments its recorder writes hold them) are not played back.
- Prints: frames in, plans out, braking controls, σ²_s percentiles and camera → candidates latency.
"""
import argparse
import importlib
import statistics
import sys
import threading
import time
from pathlib import Path

import rclpy
import rclpy.time
from rclpy.executors import SingleThreadedExecutor
from rclpy.serialization import deserialize_message
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from tqdm import tqdm

ROOT = Path(__file__).resolve().parent.parent
OUTPUTS = {  # what the node publishes, recorded
    "/endfuser/candidates": "endfuser_msgs/msg/TrajectoryCandidates",
    "/endfuser/trajectory": "nav_msgs/msg/Path",
    "/carla/ego_vehicle/vehicle_control_cmd": "carla_msgs/msg/CarlaEgoVehicleControl",
    "/endfuser/speed_variance": "std_msgs/msg/Float32",
    "/endfuser/cmd_vel": "geometry_msgs/msg/Twist",
    "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
}
NOT_PLAYED = set(OUTPUTS) | {"/endfuser/markers", "/endfuser/transition_event", "/rosout", "/parameter_events"}
CAMERA = "sensor_msgs/msg/Image"


def msg_class(name):
    """`pkg/msg/Type` as the rosidl-generated Python class."""
    pkg, _, ty = name.split("/")
    return getattr(importlib.import_module(f"{pkg}.msg"), ty)


def typestore():
    """Jazzy's types and this repository's msg/ packages, for reading and writing bags."""
    ts = get_typestore(Stores.ROS2_JAZZY)
    for f in sorted((ROOT / "msg").glob("*/msg/*.msg")):
        ts.register(get_types_from_msg(f.read_text(), f"{f.parent.parent.name}/msg/{f.stem}"))
    return ts


def recorded_qos(conn):
    """The QoS the recording's publisher offered (as `ros2 bag play` replays it): a latched topic stays latched,
    since a volatile publisher cannot match a transient-local subscriber such as the node's route. Else keep-last 10."""
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    offered = getattr(getattr(conn, "ext", None), "offered_qos_profiles", None) or []
    if offered and getattr(offered[0].durability, "name", "") == "TRANSIENT_LOCAL":
        return QoSProfile(depth=max(1, int(offered[0].depth)), durability=DurabilityPolicy.TRANSIENT_LOCAL, reliability=ReliabilityPolicy.RELIABLE)
    return 10


def pct(v, q):
    return statistics.quantiles(v, n=100)[q - 1] if len(v) >= 2 else (v[0] if v else float("nan"))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("bag")
    ap.add_argument("--remap", action="append", default=[], metavar="FROM:=TO", help="publish a bag topic under another name")
    ap.add_argument("--rate", type=float, default=1.0, help="replay speed (1 = the bag's pace)")
    ap.add_argument("--clock", action="store_true", help="publish the bag's time on /clock (for use_sim_time)")
    ap.add_argument("--record", help="write the node's outputs to this new rosbag2 (MCAP)")
    ap.add_argument("--settle", type=float, default=1.0, help="seconds to wait for outputs after the last message")
    a = ap.parse_args()
    remap = dict(r.split(":=", 1) for r in a.remap)
    ts = typestore()

    rclpy.init()
    node = rclpy.create_node("bag_replay")
    received = {t: [] for t in OUTPUTS}  # (receive time ns, bytes)
    for topic, ty in OUTPUTS.items():
        node.create_subscription(msg_class(ty), topic, lambda b, t=topic: received[t].append((time.time_ns(), b)), 10, raw=True)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    threading.Thread(target=executor.spin, daemon=True).start()

    with AnyReader([Path(a.bag)], default_typestore=ts) as reader:
        played = [c for c in reader.connections if c.topic not in NOT_PLAYED]
        pubs = {c.topic: node.create_publisher(msg_class(c.msgtype), remap.get(c.topic, c.topic), recorded_qos(c)) for c in played}
        cameras = {c.topic for c in played if c.msgtype == CAMERA}
        clock = node.create_publisher(msg_class("rosgraph_msgs/msg/Clock"), "/clock", 10) if a.clock else None
        time.sleep(1.0)  # discovery
        late_ms, sent_at, frames = [], {}, 0
        t0_bag, t0 = None, time.perf_counter()
        total = sum(c.msgcount for c in played)
        for conn, stamp_ns, raw in tqdm(reader.messages(connections=played), total=total, unit="msg", desc="replay"):
            t0_bag = stamp_ns if t0_bag is None else t0_bag
            due = t0 + (stamp_ns - t0_bag) / 1e9 / a.rate
            while (wait := due - time.perf_counter()) > 0:
                time.sleep(min(wait, 0.01))
            if clock is not None:
                clock.publish(msg_class("rosgraph_msgs/msg/Clock")(clock=rclpy.time.Time(nanoseconds=stamp_ns).to_msg()))
            pubs[conn.topic].publish(bytes(raw))
            late_ms.append((time.perf_counter() - due) * 1e3)
            if conn.topic in cameras:
                frames += 1
                header = ts.deserialize_cdr(raw, CAMERA).header.stamp
                sent_at[(header.sec, header.nanosec)] = time.time_ns()
    time.sleep(a.settle)
    executor.shutdown()

    cands = [deserialize_message(b, msg_class(OUTPUTS["/endfuser/candidates"])) for _, b in received["/endfuser/candidates"]]
    controls = [deserialize_message(b, msg_class(OUTPUTS["/carla/ego_vehicle/vehicle_control_cmd"])) for _, b in received["/carla/ego_vehicle/vehicle_control_cmd"]]
    ms = [(t - sent_at[(c.header.stamp.sec, c.header.stamp.nanosec)]) / 1e6 for (t, _), c in zip(received["/endfuser/candidates"], cands)
          if (c.header.stamp.sec, c.header.stamp.nanosec) in sent_at]
    var = [c.speed_variance for c in cands]
    brakes = sum(c.brake == 1.0 and c.throttle == 0.0 for c in controls)
    print(f"frames in {frames}, plans out {len(cands)} ({100 * len(cands) / max(frames, 1):.0f} %), controls {len(controls)} "
          f"({brakes} full brakes)")
    print(f"publish jitter p95 {pct(late_ms, 95):.1f} ms, worst stall {max(late_ms, default=0):.1f} ms")
    if var:
        print(f"σ²_s p5 / p50 / p95: {pct(var, 5):.4f} / {statistics.median(var):.4f} / {pct(var, 95):.4f} (m/s)²")
    if ms:
        print(f"camera → candidates latency p50 / p95: {statistics.median(ms):.1f} / {pct(ms, 95):.1f} ms")
    if a.record:
        with Writer(Path(a.record), version=9, storage_plugin=StoragePlugin.MCAP) as w:
            conns = {t: w.add_connection(t, ty, typestore=ts) for t, ty in OUTPUTS.items() if received[t]}
            for t, c in conns.items():
                for stamp, b in received[t]:
                    w.write(c, stamp, b)
        print(f"recorded {sum(map(len, received.values()))} output messages to {a.record}")
    node.destroy_node()
    rclpy.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
