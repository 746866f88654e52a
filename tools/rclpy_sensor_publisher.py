"""An rclpy sensor publisher on rmw_fastrtps_cpp, the way a test harness is written: a 1024x256 bgra8 image, a
30k-point xyzi float32 cloud, a PointStamped target and a Float32 speed at --hz for --seconds, on the carla-ros-bridge
topics with the bridge's frame ids (default QoS: reliable, keep last 5). `--subscribe` also subscribes to the node's
outputs through a MultiThreadedExecutor with Python callbacks; by default it publishes only. Prints a JSON line with
the publish jitter. Run by tools/bench_publishers.py after `source launch_scripts/ros_env.sh`."""
import argparse
import json
import statistics
import threading
import time

import numpy as np
import rclpy
from carla_msgs.msg import CarlaEgoVehicleControl
from diagnostic_msgs.msg import DiagnosticArray
from endfuser_msgs.msg import TrajectoryCandidates
from geometry_msgs.msg import PointStamped
from rclpy.executors import MultiThreadedExecutor
from sensor_msgs.msg import Image, PointCloud2, PointField
from std_msgs.msg import Float32


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--hz", type=float, default=10.0)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--subscribe", action="store_true")
    a = ap.parse_args()
    rclpy.init()
    node = rclpy.create_node("sensor_publisher")
    cam = node.create_publisher(Image, "/carla/ego_vehicle/rgb_front/image", 5)
    lid = node.create_publisher(PointCloud2, "/carla/ego_vehicle/lidar", 5)
    spd = node.create_publisher(Float32, "/carla/ego_vehicle/speedometer", 5)
    tgt = node.create_publisher(PointStamped, "/endfuser/target_point", 5)
    if a.subscribe:
        got = []
        for ty, topic in [(TrajectoryCandidates, "/endfuser/candidates"), (CarlaEgoVehicleControl, "/carla/ego_vehicle/vehicle_control_cmd"),
                          (DiagnosticArray, "/diagnostics")]:
            node.create_subscription(ty, topic, lambda m: got.append(m), 10)
        ex = MultiThreadedExecutor()
        ex.add_node(node)
        threading.Thread(target=ex.spin, daemon=True).start()
    rng = np.random.default_rng(0)
    pts = np.zeros((30000, 4), np.float32)
    pts[:, 0], pts[:, 1], pts[:, 2] = rng.uniform(-30, 30, 30000), rng.uniform(-30, 30, 30000), rng.uniform(-2.4, 0.5, 30000)
    img = Image(height=256, width=1024, encoding="bgra8", step=4096, data=bytes(256 * 4096))
    img.header.frame_id = "ego_vehicle/rgb_front"
    fields = [PointField(name=n, offset=4 * i, datatype=PointField.FLOAT32, count=1) for i, n in enumerate("xyz")] + \
        [PointField(name="intensity", offset=12, datatype=PointField.FLOAT32, count=1)]
    cloud = PointCloud2(height=1, width=30000, fields=fields, is_bigendian=False, point_step=16, row_step=16 * 30000, data=pts.tobytes(), is_dense=True)
    cloud.header.frame_id = "ego_vehicle/lidar"
    target = PointStamped()
    target.header.frame_id = "ego_vehicle"
    target.point.x = 20.0
    late = []
    t0 = time.perf_counter()
    for i in range(int(a.seconds * a.hz)):
        due = t0 + i / a.hz
        while (w := due - time.perf_counter()) > 0:
            time.sleep(min(w, 0.005))
        late.append((time.perf_counter() - due) * 1e3)
        stamp = node.get_clock().now().to_msg()
        img.header.stamp = cloud.header.stamp = target.header.stamp = stamp
        cam.publish(img)
        lid.publish(cloud)
        spd.publish(Float32(data=4.0))
        tgt.publish(target)
    late.sort()
    print(json.dumps({"frames": len(late), "jitter_p95_ms": late[int(0.95 * (len(late) - 1))], "worst_ms": late[-1],
                      "jitter_median_ms": statistics.median(late)}), flush=True)


if __name__ == "__main__":
    main()
