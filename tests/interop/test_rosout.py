"""The node's log records on /rosout (rcl_interfaces/msg/Log), at the level `--ros-args --log-level` sets, as
rclcpp publishes them (rqt_console, Foxglove), and start-up warnings for remap rules that name none of its topics."""
import time

import ros_peer as rp

LEVELS = {"DEBUG": 10, "INFO": 20, "WARN": 30, "ERROR": 40, "FATAL": 50}


def rosout_records(peer, seconds):
    # rcl's /rosout QoS: reliable, transient local (a console that joins late still gets the start-up).
    r = peer.reader("/rosout", "rcl_interfaces/msg/Log", rp.reliable(1000, latched=True))
    got = []
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        got += rp.valid(r.take(N=1000))
        time.sleep(0.05)
    return got


def test_rosout_carries_the_records_at_the_log_level(tmp_path):
    peer = rp.Peer(tmp_path)
    # RUST_LOG unset: the command line alone decides. `/root/nope` stands for a `~/nope` the shell expanded.
    node, log = rp.start_node_ready(peer, "-p", "init_random_preset:=lite", "--log-level", "warn", "-r", "/root/nope:=/elsewhere", "-r", "~/cmd_vel:=/vehicle/cmd_vel",
                                    env={"RUST_LOG": None, "HOME": "/root"})
    try:
        warn = rosout_records(peer, 3.0)
    finally:
        rp.stop_node(node)
    node, log_info = rp.start_node_ready(peer, "-p", "init_random_preset:=lite", "--log-level", "info", env={"RUST_LOG": None})
    try:
        info = rosout_records(peer, 3.0)
    finally:
        rp.stop_node(node)
        peer.running = False
    assert warn and info, "".join(log + log_info)
    # At warn: only warnings and above, among them the unmatched rule, named, with the hint; the rule that applies
    # is not reported.
    assert {m.level for m in warn} <= {30, 40, 50}, sorted({m.level for m in warn})
    unused = [m for m in warn if "remap rule `/root/nope:=/elsewhere` matches no topic" in m.msg]
    assert len(unused) == 1 and "quote the rule" in unused[0].msg, [m.msg for m in warn]
    assert not [m for m in warn if "cmd_vel:=" in m.msg]
    # At info: the start-up's topic lines, each record attributed as rclcpp does (logger name, source location).
    topic_lines = [m for m in info if m.level == LEVELS["INFO"] and "→ /endfuser/cmd_vel" in m.msg]
    assert topic_lines, [m.msg for m in info][:20]
    m = topic_lines[0]
    assert m.name == "endfuser" and m.file.endswith("src/ros/node.rs") and m.line > 0 and m.function.startswith("endfuser::ros::node")
    assert abs(m.stamp.sec - time.time()) < 120, "stamped with the system clock"
    # The same lines on stderr, so nothing is lost for a terminal user.
    assert any("→ /endfuser/cmd_vel" in line for line in log_info)
    # Dependencies stay quiet by default: errors only, no rustdds / ros2_client warnings or chatter on stderr.
    chatter = [line for line in log + log_info for lvl in ("WARN", "INFO", "DEBUG") if f" {lvl} rustdds" in line or f" {lvl} ros2_client" in line]
    assert not chatter, chatter[:5]
    print("dependency error lines:", *[line.strip()[:300] for line in log + log_info if " ERROR rustdds" in line or " ERROR ros2_client" in line], sep="\n  ")
