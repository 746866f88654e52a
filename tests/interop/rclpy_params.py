"""The node's parameters as an rclpy user reaches them: AsyncParameterClient on rmw_fastrtps_cpp (list, get,
describe, an accepted and a refused set) and a /parameter_events subscription. Prints one JSON object; run by
test_rclpy.py after `source launch_scripts/ros_env.sh`."""
import json
import sys
import time

import rclpy
from rcl_interfaces.msg import ParameterEvent
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient


def wait(node, future, timeout=20.0):
    rclpy.spin_until_future_complete(node, future, timeout_sec=timeout)
    if not future.done():
        raise SystemExit(f"no reply within {timeout} s")
    return future.result()


def main():
    rclpy.init()
    node = rclpy.create_node("param_probe")
    events = []
    node.create_subscription(ParameterEvent, "/parameter_events", events.append, 10)
    client = AsyncParameterClient(node, sys.argv[1] if len(sys.argv) > 1 else "/endfuser")
    if not client.wait_for_services(timeout_sec=30.0):
        raise SystemExit("the node's parameter services did not appear")
    listed = wait(node, client.list_parameters()).result.names
    got = wait(node, client.get_parameters(["num_candidates", "selection"])).values
    desc = wait(node, client.describe_parameters(["num_candidates"])).descriptors[0]
    ok = wait(node, client.set_parameters([Parameter("num_candidates", Parameter.Type.INTEGER, 64)])).results[0]
    bad = wait(node, client.set_parameters([Parameter("num_candidates", Parameter.Type.INTEGER, 100000)])).results[0]
    after = wait(node, client.get_parameters(["num_candidates"])).values[0]
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline and not any(p.name == "num_candidates" for e in events for p in e.changed_parameters):
        rclpy.spin_once(node, timeout_sec=0.2)
    changed = [(p.name, p.value.integer_value) for e in events if e.node.endswith("endfuser") for p in e.changed_parameters]
    print(json.dumps({
        "listed": list(listed),
        "num_candidates": got[0].integer_value,
        "selection": got[1].string_value,
        "range": [desc.integer_range[0].from_value, desc.integer_range[0].to_value] if desc.integer_range else None,
        "accepted": ok.successful,
        "refused": bad.successful,
        "refused_reason": bad.reason,
        "after": after.integer_value,
        "events": changed,
    }), flush=True)
    node.destroy_node()
    rclpy.shutdown()


if __name__ == "__main__":
    main()
