"""The node's graph as an rclpy user sees it on rmw_fastrtps_cpp: node names, topic names and types, each
publisher's QoS (get_publishers_info_by_topic), /rosout records and /diagnostics statuses. Prints one JSON object;
run by test_rclpy.py after `source launch_scripts/ros_env.sh`."""
import json
import sys
import time

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import Log
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy


def main():
    rclpy.init()
    node = rclpy.create_node("graph_probe")
    logs, diags = [], []
    latched = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    node.create_subscription(Log, "/rosout", logs.append, latched)
    node.create_subscription(DiagnosticArray, "/diagnostics", diags.append, 10)
    deadline = time.monotonic() + float(sys.argv[1] if len(sys.argv) > 1 else 20)
    while time.monotonic() < deadline and not ("endfuser" in node.get_node_names() and diags and logs):
        rclpy.spin_once(node, timeout_sec=0.2)
    for _ in range(15):  # a little longer, for the discovery of every endpoint
        rclpy.spin_once(node, timeout_sec=0.2)
    topics = dict(node.get_topic_names_and_types())
    qos = {}
    for t in topics:
        info = [i for i in node.get_publishers_info_by_topic(t) if i.node_name == "endfuser"]
        if info:
            qos[t] = [{"reliability": i.qos_profile.reliability.name, "durability": i.qos_profile.durability.name} for i in info]
    print(json.dumps({
        "nodes": node.get_node_names_and_namespaces(),
        "topics": {k: list(v) for k, v in topics.items()},
        "qos": qos,
        "rosout": [{"name": m.name, "level": int.from_bytes(m.level, "little") if isinstance(m.level, bytes) else int(m.level), "msg": m.msg} for m in logs],
        "diagnostics": sorted({s.name for a in diags for s in a.status}),
    }), flush=True)
    node.destroy_node()
    rclpy.shutdown()


if __name__ == "__main__":
    main()
