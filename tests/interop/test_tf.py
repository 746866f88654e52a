"""Sensor mounts from /tf_static (tf2_msgs/TFMessage), as carla-ros-bridge publishes them: the LiDAR's mount from TF
wins over `lidar.extrinsics`, the diagnostics say which source is in use and what the mount is, and a cloud in a
frame that TF does not place is malformed. (That a TF mount and the same mount by parameter give the same BEV is
checked in src/ros/state.rs.)"""
import math
import time

import pytest

import ros_peer as rp

pytestmark = pytest.mark.skipif(not rp.in_own_netns(), reason="DDS tests run only inside their own network namespace")


def tf_static(peer, parent, child, xyz, yaw):
    P = peer.msg
    t = P("geometry_msgs/msg/TransformStamped", header=peer.header(time.time_ns(), parent), child_frame_id=child,
          transform=P("geometry_msgs/msg/Transform", translation=P("geometry_msgs/msg/Vector3", x=xyz[0], y=xyz[1], z=xyz[2]),
                      rotation=P("geometry_msgs/msg/Quaternion", x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))))
    return P("tf2_msgs/msg/TFMessage", transforms=[t])


def inputs_diag(peer):
    return rp.latest_diag(peer, ": inputs")[1]


def test_lidar_mount_from_tf_static_and_frames_checked(tmp_path):
    peer = rp.Peer(tmp_path)
    # tf2's static QoS: reliable, transient local; published before the node starts, as a latched mount is.
    w = peer.writer("/tf_static", "tf2_msgs/msg/TFMessage", rp.reliable(100, latched=True))
    w.write(tf_static(peer, "ego_vehicle", "ego_vehicle/lidar", (0.7, -0.4, 2.1), 0.2))
    node, log = rp.start_node_ready(peer, "-p", "init_random_preset:=lite", "-p", "torch_threads:=1", "-p", "expected_rate_hz:=10.0")
    try:
        with rp.Stream(peer, hz=10.0):
            rp.wait_for(lambda: "lidar_extrinsics_source" in inputs_diag(peer), 30, "a frame planned with a known mount")
            time.sleep(1.5)
            d = inputs_diag(peer)
            # A cloud in a frame neither configured nor on TF.
            before = int(d.get("malformed.lidar.frame_id", 0))
            cloud = rp.Stream(peer).frame(time.time_ns())["lidar"]
            cloud.header.frame_id = "velodyne"
            peer.writers["lidar"].write(cloud)
            time.sleep(2.5)
            after = inputs_diag(peer)
    finally:
        rp.stop_node(node)
        peer.running = False
    assert d["lidar_extrinsics_source"] == "tf", d
    x, y, z, roll, pitch, yaw = (float(v) for v in d["lidar_extrinsics"].strip("[]").split(","))
    assert (x, y, z, roll, pitch) == pytest.approx((0.7, -0.4, 2.1, 0.0, 0.0), abs=1e-3) and yaw == pytest.approx(0.2, abs=1e-4), d
    assert d["camera_extrinsics_source"].startswith("none"), "no camera mount on TF here"
    assert int(after.get("malformed.lidar.frame_id", 0)) == before + 1, after


def test_without_tf_the_parameter_mount_is_used(tmp_path):
    peer = rp.Peer(tmp_path)
    node, log = rp.start_node_ready(peer, "-p", "init_random_preset:=lite", "-p", "torch_threads:=1", "-p", "expected_rate_hz:=10.0",
                                    "-p", "lidar.extrinsics:=[0.5, 0.0, 2.0, 0.0, 0.0, 0.0]")
    try:
        with rp.Stream(peer, hz=10.0):
            rp.wait_for(lambda: "lidar_extrinsics_source" in inputs_diag(peer), 30, "a planned frame")
            d = inputs_diag(peer)
    finally:
        rp.stop_node(node)
        peer.running = False
    assert d["lidar_extrinsics_source"] == "parameter", d
    assert [float(v) for v in d["lidar_extrinsics"].strip("[]").split(",")] == pytest.approx([0.5, 0.0, 2.0, 0.0, 0.0, 0.0], abs=1e-4)
