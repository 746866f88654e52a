"""Print the endfuser node's candidate sets and speed variance (run after `source launch_scripts/ros_env.sh`)."""
import statistics

import rclpy
from rclpy.executors import ExternalShutdownException
from endfuser_msgs.msg import TrajectoryCandidates
from std_msgs.msg import Float32


def on_candidates(m):
    print(f"candidates: {m.num_candidates} x {m.num_waypoints} waypoints, speed variance {m.speed_variance:.9g}, "
          f"sample variance of the speeds {statistics.variance(m.speeds):.9g}, brake {m.safety_brake}", flush=True)


rclpy.init()
node = rclpy.create_node("candidates_listener")
node.create_subscription(TrajectoryCandidates, "/endfuser/candidates", on_candidates, 10)
node.create_subscription(Float32, "/endfuser/speed_variance", lambda m: print(f"speed_variance: {m.data:.9g}", flush=True), 10)
try:
    rclpy.spin(node)
except (KeyboardInterrupt, ExternalShutdownException):
    pass
