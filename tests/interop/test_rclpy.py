"""rclpy (ROS 2 Jazzy's wheels from PyPI, rmw_fastrtps_cpp) against the node: the README's rclpy example,
examples/rclpy_subscriber.py, run as a user runs it (after `source launch_scripts/ros_env.sh`, with the messages
launch_scripts/setup_ros.sh built), while the Cyclone peer of tools/ros_peer.py feeds the node camera, LiDAR, speed
and target point.

The DDS test runs only inside its own network namespace (launch_scripts/test.sh does `unshare -n`); node and example
also get ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST (ros_peer.NODE_ENV), which both honour.
"""
import json
import math
import statistics
import re
import signal
import subprocess
import time

import pytest

import ros_peer as rp

EXAMPLE = rp.ROOT / "examples" / "rclpy_subscriber.py"
ROS_ENV = rp.ROOT / "launch_scripts" / "ros_env.sh"
CANDIDATES = re.compile(r"candidates: (\d+) x (\d+) waypoints, speed variance (\S+), "
                        r"sample variance of the speeds (\S+), brake (True|False)$")


def in_ros_env(command):
    return ["bash", "-c", f'source "{ROS_ENV}" && {command}']


def probe_against_node(script, *args, env=None):
    """Start the node (the shipped lite weights, one torch thread), run the rclpy probe `script` of this folder
    against it, stop the node; the probe's last line, a JSON object."""
    node, log = rp.start_node("-p", f"weights:={rp.ROOT / 'weights' / 'lite.safetensors'}", "-p", "torch_threads:=1", env=env)
    try:
        probe = subprocess.run(in_ros_env(f'exec python "{rp.ROOT / "tests" / "interop" / script}" {" ".join(args)}'),
                               capture_output=True, text=True, timeout=120)
    finally:
        rp.stop_node(node)
    assert probe.returncode == 0, f"{probe.stdout}\n{probe.stderr}\nthe node's log:\n{''.join(log[-20:])}"
    return json.loads(probe.stdout.strip().splitlines()[-1])


def replay_into_node(peer, bag, out, expected_hz):
    """Start the node (the shipped lite weights, one torch thread), play `bag` into it with launch_scripts/replay_bag.py
    recording the outputs to `out`, stop the node; the harness's run and its frames in and plans out."""
    node, log = rp.start_node_ready(peer, "-p", f"weights:={rp.ROOT / 'weights' / 'lite.safetensors'}", "-p", "torch_threads:=1",
                                    "-p", f"expected_rate_hz:={expected_hz}")
    try:
        r = subprocess.run(in_ros_env(f'exec python "{rp.ROOT / "launch_scripts" / "replay_bag.py"}" "{bag}" --record "{out}"'),
                           capture_output=True, text=True, timeout=180)
    finally:
        rp.stop_node(node)
        peer.running = False
    assert r.returncode == 0, f"{r.stdout}\n{r.stderr}\nthe node's log:\n{''.join(log[-20:])}"
    frames, plans = map(int, re.search(r"frames in (\d+), plans out (\d+)", r.stdout).groups())
    return r, frames, plans


def test_readme_shows_the_example_as_it_is():
    blocks = re.findall(r"```python\n(.*?)```", (rp.ROOT / "README.md").read_text(), re.S)
    assert EXAMPLE.read_text() in blocks, "the README's rclpy example differs from examples/rclpy_subscriber.py"


@pytest.mark.skipif(not rp.in_own_netns(), reason="DDS tests run only inside their own network namespace")
def test_example_prints_the_nodes_candidates(tmp_path):
    probe = subprocess.run(in_ros_env('python -c "import rclpy; print(rclpy.get_rmw_implementation_identifier())"'),
                           capture_output=True, text=True, timeout=120)
    assert probe.returncode == 0, f"rclpy with launch_scripts/ros_env.sh (run launch_scripts/setup_ros.sh):\n{probe.stderr}"
    assert probe.stdout.strip() == "rmw_fastrtps_cpp"

    peer = rp.Peer(tmp_path)
    node, log = rp.start_node_ready(peer, "-p", f"weights:={rp.ROOT / 'weights' / 'lite.safetensors'}", "-p", "torch_threads:=1")
    try:
        example, out = rp.start_process(in_ros_env(f'exec python "{EXAMPLE}"'))
        try:
            with rp.Stream(peer, hz=10.0):
                rp.wait_for(lambda: min(sum(line.startswith(k) for line in out) for k in ("candidates:", "speed_variance:")) >= 10
                            or example.poll() is not None, 60, "10 candidate sets and 10 speed variances printed by the example")
        finally:
            example.send_signal(signal.SIGINT)
            example.wait(10)
    finally:
        rp.stop_node(node)
        peer.running = False
    text = "".join(out)
    assert example.returncode == 0, f"the example exited with {example.returncode} (Ctrl-C must end it quietly):\n{text}"

    sets = [CANDIDATES.match(line.strip()) for line in out if line.startswith("candidates:")]
    assert len(sets) >= 10 and all(sets), f"the example's output:\n{text}\nthe node's log:\n{''.join(log[-20:])}"
    for m in sets:
        n, waypoints, var_s, sample_var = int(m[1]), int(m[2]), float(m[3]), float(m[4])
        assert (n, waypoints) == (128, 8), m[0]
        # σ²_s is the sample variance (n − 1) of the speeds; the node computes it in f64 and publishes float32, both
        # rounded to float32's 7 digits.
        assert math.isclose(var_s, sample_var, rel_tol=1e-6, abs_tol=1e-9), m[0]
    # ~/speed_variance carries the same σ²_s as the candidate set of its frame (the first or last frame of the run
    # may reach only one of the two subscriptions).
    variances = {m[3] for m in sets}
    on_topic = [line.split(": ")[1].strip() for line in out if line.startswith("speed_variance:")]
    assert len(on_topic) >= 10, text
    assert sum(v in variances for v in on_topic) >= len(on_topic) - 2, text


@pytest.mark.skipif(not rp.in_own_netns(), reason="DDS tests run only inside their own network namespace")
def test_parameters_through_rclpys_async_parameter_client(tmp_path):
    r = probe_against_node("rclpy_params.py", "/endfuser")
    assert {"num_candidates", "ddim_steps", "safety_lambda", "weights"} <= set(r["listed"]), r["listed"]
    assert (r["num_candidates"], r["selection"]) == (128, "random")
    assert r["range"] == [2, 1024], "the contract's range, as ParameterDescriptor.integer_range"
    assert r["accepted"] and r["after"] == 64, r
    assert not r["refused"] and "1024" in r["refused_reason"], r
    # One event for the accepted set, none for the refused one.
    assert ["num_candidates", 64] in r["events"] and ["num_candidates", 100000] not in r["events"], r["events"]


@pytest.mark.skipif(not rp.in_own_netns(), reason="DDS tests run only inside their own network namespace")
def test_rclpy_sees_the_brake_when_the_lidar_stops_and_on_sigint(tmp_path):
    peer = rp.Peer(tmp_path)
    node, log = rp.start_node_ready(peer, "-p", f"weights:={rp.ROOT / 'weights' / 'lite.safetensors'}", "-p", "torch_threads:=1",
                                    "-p", "expected_rate_hz:=10.0")
    probe, out = rp.start_process(in_ros_env(f'exec python "{rp.ROOT / "tests" / "interop" / "rclpy_controls.py"}" 60'))
    try:
        rp.wait_for(lambda: any('"ready"' in line for line in out) or probe.poll() is not None, 60, "the rclpy probe")
        with rp.Stream(peer, hz=10.0) as s:
            time.sleep(3.0)
            t_stop = time.monotonic()
            s.skip.add("lidar")
            time.sleep(2.0)
            t_sig = time.monotonic()
            rc = rp.stop_node(node, timeout=10)
        time.sleep(1.0)
    finally:
        if node.poll() is None:
            node.kill()
        peer.running = False
        probe.send_signal(signal.SIGINT)
        probe.wait(10)
    got = [json.loads(line) for line in out if line.startswith('{"t"')]
    brake = lambda c: c["brake"] == 1.0 and c["throttle"] == 0.0 and c["steer"] == 0.0
    before = [c for c in got if c["t"] < t_stop]
    assert any(not brake(c) for c in before), f"rclpy received controls that drive before the LiDAR stopped: {before[-5:]}"
    # input_timeout_s is 0.5 s: from 1 s after the last cloud on, only full brakes.
    stopped = [c for c in got if t_stop + 1.0 < c["t"] < t_sig]
    assert stopped and all(brake(c) for c in stopped), f"{len(stopped)} controls after the LiDAR stopped: {stopped[:5]}"
    assert rc == 0, "".join(log[-20:])
    after = [c for c in got if c["t"] > t_sig]
    assert after and brake(after[-1]), f"the last control rclpy received after SIGINT is a full brake: {after[-3:]}"
    print(f"rclpy: {len(before)} controls before the dropout, {len(stopped)} brakes during it, {len(after)} after SIGINT")


@pytest.mark.skipif(not rp.in_own_netns(), reason="DDS tests run only inside their own network namespace")
def test_graph_qos_rosout_and_diagnostics_as_rclpy_reports_them(tmp_path):
    # The node's own log filter (the other tests set RUST_LOG=warn), so that its INFO records reach /rosout.
    g = probe_against_node("rclpy_graph.py", "30", env={"RUST_LOG": None})
    assert ["endfuser", "/"] in g["nodes"], g["nodes"]
    # The node's topic table (ros::topics, which the node is wired from), as `endfuser topics` prints it.
    table = json.loads(subprocess.run([str(rp.ROOT / "target" / "release" / "endfuser"), "topics"], capture_output=True, text=True, check=True).stdout)
    for s in table:
        if s["conditional"]:
            continue
        topic = s["name"].replace("~/", "/endfuser/")
        ty = f"{s['package']}/msg/{s['type_name']}"
        assert ty in g["topics"].get(topic, []), f"{topic}: {g['topics'].get(topic)}"
        if s["direction"] == "out" and s["qos"] not in ("parameter_events", "rosout"):
            assert g["qos"].get(topic) and all(q["reliability"] == "RELIABLE" for q in g["qos"][topic]), (topic, g["qos"].get(topic))
    # The control is reliable; /rosout has rcl's QoS, reliable and transient local.
    assert g["qos"]["/carla/ego_vehicle/vehicle_control_cmd"] and all(q["reliability"] == "RELIABLE" for q in g["qos"]["/carla/ego_vehicle/vehicle_control_cmd"]), g["qos"]
    assert {"reliability": "RELIABLE", "durability": "TRANSIENT_LOCAL"} in g["qos"]["/rosout"], g["qos"]
    # The start-up records, at INFO (20), under the node's logger name, from a console started after them.
    assert any(r["name"] == "endfuser" and r["level"] == 20 and "running" in r["msg"] for r in g["rosout"]), g["rosout"][:5]
    assert {"endfuser: inference", "endfuser: inputs", "endfuser: uncertainty"} <= set(g["diagnostics"]), g["diagnostics"]


@pytest.mark.skipif(not rp.in_own_netns(), reason="DDS tests run only inside their own network namespace")
def test_replay_of_the_projects_own_recording(tmp_path):
    """A drive recorded by `endfuser sim collect --bag` (camera and LiDAR at TF++'s 4 Hz, speed and odometry at
    20 Hz, the latched route, /clock), replayed at its recorded timing by launch_scripts/replay_bag.py: the outputs
    decode with the rosidl-built packages (the harness's summary does that), the shapes are right, σ²_s is the sample
    variance of the speeds, the control stays within its ranges, ≥ 95 % of the frames are planned, and the followed
    trajectory is the candidate at `selected_index`."""
    from rosbags.highlevel import AnyReader

    data = tmp_path / "drive"
    subprocess.run([str(rp.ROOT / "target" / "release" / "endfuser"), "sim", "collect", "--out", str(data), "--routes", "1", "--towns", "1",
                    "--seconds", "12", "--seed", "0", "--jobs", "1", "--bag", "--no-shift-camera"], check=True, capture_output=True, timeout=300)
    bag = next(data.rglob("metadata.yaml")).parent
    peer, out = rp.Peer(tmp_path), tmp_path / "outputs"
    r, frames, plans = replay_into_node(peer, bag, out, 4.0)
    assert frames >= 40 and plans >= 0.95 * frames, r.stdout
    with AnyReader([out], default_typestore=peer.ts) as reader:
        got = {t: [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages(connections=[c for c in reader.connections if c.topic == t])]
               for t in ("/endfuser/candidates", "/endfuser/trajectory", "/carla/ego_vehicle/vehicle_control_cmd")}
    cands, paths, controls = got["/endfuser/candidates"], got["/endfuser/trajectory"], got["/carla/ego_vehicle/vehicle_control_cmd"]
    assert len(cands) >= 0.95 * frames and controls
    for c in controls:
        assert 0.0 <= c.throttle <= 1.0 and 0.0 <= c.brake <= 1.0 and -1.0 <= c.steer <= 1.0, c
    by_stamp = {(p.header.stamp.sec, p.header.stamp.nanosec): p for p in paths}
    followed = 0
    for c in cands:
        assert (c.num_candidates, c.num_waypoints, len(c.waypoints), len(c.speeds)) == (128, 8, 128 * 8 * 2, 128)
        assert math.isclose(c.speed_variance, statistics.variance(c.speeds), rel_tol=1e-5, abs_tol=1e-8)
        p = by_stamp.get((c.header.stamp.sec, c.header.stamp.nanosec))
        if p is None or c.selected_index < 0:
            continue
        wp = c.waypoints[16 * c.selected_index:16 * (c.selected_index + 1)]
        assert [v for q in p.poses for v in (q.pose.position.x, q.pose.position.y)] == pytest.approx([float(v) for v in wp], abs=1e-5)
        followed += 1
    assert followed >= 0.9 * len(cands), f"{followed} of {len(cands)} candidate sets had their followed trajectory recorded"
    print(r.stdout.strip().splitlines()[-5:])


@pytest.mark.skipif(not rp.in_own_netns(), reason="DDS tests run only inside their own network namespace")
def test_replay_bag_plays_a_bag_into_the_node_and_records_its_outputs(tmp_path):
    """launch_scripts/replay_bag.py, as the README shows it, on a 5 s MCAP of 10 Hz sensor streams."""
    from rosbags.highlevel import AnyReader

    peer = rp.Peer(tmp_path)
    bag, out = tmp_path / "sensors", tmp_path / "outputs"
    rp.make_bag(peer.ts, bag, 5.0, time.time_ns())
    r, frames, plans = replay_into_node(peer, bag, out, 10.0)
    assert frames == 50 and plans >= 0.95 * frames, r.stdout
    assert re.search(r"publish jitter p95 [\d.]+ ms, worst stall [\d.]+ ms", r.stdout), r.stdout
    with AnyReader([out], default_typestore=peer.ts) as reader:
        conns = [c for c in reader.connections if c.topic == "/endfuser/candidates"]
        cands = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages(connections=conns)]
    assert len(cands) >= 0.95 * frames
    for c in cands:
        assert (c.num_candidates, c.num_waypoints, len(c.waypoints)) == (128, 8, 128 * 8 * 2)
        assert math.isclose(c.speed_variance, statistics.variance(c.speeds), rel_tol=1e-5, abs_tol=1e-8)
    print(r.stdout.strip().splitlines()[-5:])
