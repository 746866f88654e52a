"""Print every carla_msgs/CarlaEgoVehicleControl the node publishes, as an rclpy user receives it on
rmw_fastrtps_cpp (reliable, keep last 10): one JSON line per message with the receive time (monotonic s). Run by
test_rclpy.py after `source launch_scripts/ros_env.sh`; ends on SIGINT or after the seconds given."""
import json
import sys
import time

import rclpy
from carla_msgs.msg import CarlaEgoVehicleControl
from rclpy.executors import ExternalShutdownException


def main():
    rclpy.init()
    node = rclpy.create_node("control_probe")

    def on_control(m):
        print(json.dumps({"t": time.monotonic(), "throttle": m.throttle, "steer": m.steer, "brake": m.brake,
                          "stamp": [m.header.stamp.sec, m.header.stamp.nanosec]}), flush=True)

    node.create_subscription(CarlaEgoVehicleControl, "/carla/ego_vehicle/vehicle_control_cmd", on_control, 10)
    print(json.dumps({"ready": time.monotonic()}), flush=True)
    end = time.monotonic() + float(sys.argv[1] if len(sys.argv) > 1 else 60)
    try:
        while time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass


if __name__ == "__main__":
    main()
