"""Regenerate src/bag/ros2msg_defs.rs (the ros2msg schemas of every type the node records) with rosbags; run from the repository root."""
from pathlib import Path
from rosbags.typesys import Stores, get_typestore, get_types_from_msg
ts = get_typestore(Stores.ROS2_JAZZY)
for p in ["msg/carla_msgs/msg/CarlaEgoVehicleControl.msg", "msg/endfuser_msgs/msg/TrajectoryCandidates.msg"]:
    pkg = p.split("/")[1]; name = Path(p).stem
    ts.register(get_types_from_msg(Path(p).read_text(), f"{pkg}/msg/{name}"))
NAMES = ["sensor_msgs/msg/Image","sensor_msgs/msg/PointCloud2","std_msgs/msg/Float32","nav_msgs/msg/Odometry","nav_msgs/msg/Path","rosgraph_msgs/msg/Clock",
 "geometry_msgs/msg/PointStamped","std_msgs/msg/Int8","tf2_msgs/msg/TFMessage","geometry_msgs/msg/Twist","diagnostic_msgs/msg/DiagnosticArray",
 "carla_msgs/msg/CarlaEgoVehicleControl","endfuser_msgs/msg/TrajectoryCandidates"]
out = ["//! ROS 2 (jazzy) message definitions in the `ros2msg` schema format MCAP readers expect: the type's own .msg",
"//! text, then each dependency after a `====` separator line and `MSG: pkg/Type`.",
"//! Generated with rosbags (`get_typestore(Stores.ROS2_JAZZY).generate_msgdef(name, ros_version=2)`; the project's",
"//! own types registered from `msg/`).",
"pub const DEFS: &[(&str, &str)] = &["]
import json
for n in NAMES:
    d, _ = ts.generate_msgdef(n, ros_version=2)
    out.append(f"    ({json.dumps(n)}, {json.dumps(d)}),")
out.append("];")
(Path(__file__).resolve().parents[1] / "src/bag/ros2msg_defs.rs").write_text("\n".join(out) + "\n")
