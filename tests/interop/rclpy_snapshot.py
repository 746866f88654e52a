"""rclpy probe (rmw_fastrtps_cpp): call the node's ~/snapshot (std_srvs/srv/Trigger) once; prints [success, message]
as JSON."""
import json
import sys

import rclpy
from std_srvs.srv import Trigger

rclpy.init()
node = rclpy.create_node("snapshot_probe")
client = node.create_client(Trigger, sys.argv[1] if len(sys.argv) > 1 else "/endfuser/snapshot")
if not client.wait_for_service(timeout_sec=20.0):
    sys.exit("the service never appeared")
future = client.call_async(Trigger.Request())
rclpy.spin_until_future_complete(node, future, timeout_sec=30.0)
if future.result() is None:
    sys.exit("no reply")
print(json.dumps([future.result().success, future.result().message]))
node.destroy_node()
rclpy.shutdown()
