"""ROS 2 launch file for users with a ROS 2 install:

    ros2 launch launch_scripts/endfuser.launch.py [params_file:=params/endfuser.yaml] [namespace:=/planning]

Starts the endfuser node binary (built by launch_scripts/setup.sh) with a params file.
"""
from pathlib import Path

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, ExecuteProcess
from launch.substitutions import LaunchConfiguration

ROOT = Path(__file__).resolve().parents[1]


def generate_launch_description():
    params = LaunchConfiguration("params_file")
    ns = LaunchConfiguration("namespace")
    name = LaunchConfiguration("node_name")
    return LaunchDescription([
        DeclareLaunchArgument("params_file", default_value=str(ROOT / "params" / "endfuser.yaml")),
        DeclareLaunchArgument("namespace", default_value="/"),
        DeclareLaunchArgument("node_name", default_value="endfuser"),
        ExecuteProcess(
            cmd=[str(ROOT / "target" / "release" / "endfuser_node"), "--ros-args",
                 "--params-file", params, "-r", ["__ns:=", ns], "-r", ["__node:=", name]],
            cwd=str(ROOT), output="screen",
        ),
    ])
