"""The endfuser node against independent ROS 2 peers: Cyclone DDS for transport, rosbags for the bag and for the
message definitions (built from msg/*/msg/*.msg), numpy for Algorithm 1. The peer side is tools/ros_peer.py.

Run it only inside its own network namespace (launch_scripts/test.sh does `unshare -n`); both sides are also
configured for loopback-only discovery.
"""
import math
import time

import numpy as np
import pytest

import ros_peer as rp

pytestmark = pytest.mark.skipif(not rp.in_own_netns(), reason="DDS tests run only inside their own network namespace")


def alg1(wps, n):
    """Algorithm 1 from the published candidates (REP-103): speed = |wp1 − wp3|·2; yaw towards the farthest waypoint
    within TF++'s aim distance (2.25 m below 5.5 m/s, else 3.0 m; nearest if none); ddof=1 variances."""
    c = np.asarray(wps, np.float64).reshape(n, 8, 2)
    speed = np.linalg.norm(c[:, 1] - c[:, 3], axis=1) * 2
    d = np.linalg.norm(c, axis=2)
    maxd = np.where(speed < 5.5, 2.25, 3.0)[:, None]
    within = np.where(d <= maxd, d, -np.inf)
    idx = np.where(np.isfinite(within.max(1)), within.argmax(1), d.argmin(1))
    aim = c[np.arange(n), idx]
    yaw = np.degrees(np.arctan2(aim[:, 1], aim[:, 0]))
    return speed, yaw, speed.var(ddof=1), yaw.var(ddof=1)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("interop")
    peer = rp.Peer(tmp)
    node, log = rp.start_node_ready(peer, "--params-file", str(rp.ROOT / "params" / "endfuser.yaml"), "-p", "init_random_preset:=lite",
                                    "-p", "safety_rule:=false", "-p", "expected_rate_hz:=10.0", "-p", "torch_threads:=1",
                                    "-p", "lock_safety_parameters:=false")
    bag = tmp / "sensors"
    rp.make_bag(peer.ts, bag, 6.0, time.time_ns())
    yield peer, node, bag, log
    rp.stop_node(node)
    peer.running = False


def test_candidates_rate_stamps_and_speed_variance(world):
    peer, node, bag, log = world
    t0 = time.monotonic()
    sent = rp.replay(peer, bag)
    time.sleep(0.5)
    cands = peer.take("candidates", t0)
    n_in = len(sent)
    assert len(cands) >= 0.8 * n_in, f"{len(cands)} candidate sets for {n_in} input frames:\n{''.join(log[-20:])}"
    stamps = set(sent)
    for c in cands:
        assert c.header.frame_id == "base_link"
        assert (c.header.stamp.sec, c.header.stamp.nanosec) in stamps, "stamped with a sensor stamp that was sent"
        assert c.num_candidates == 128 and c.num_waypoints == 8 and abs(c.waypoint_dt - 0.25) < 1e-7
        assert len(c.waypoints) == 128 * 16 and len(c.speeds) == 128 and len(c.yaws) == 128
        speed, yaw, var_s, var_y = alg1(c.waypoints, 128)
        np.testing.assert_allclose(c.speeds, speed, rtol=1e-5, atol=1e-5)
        assert math.isclose(c.speed_variance, var_s, rel_tol=1e-4, abs_tol=1e-6), (c.speed_variance, var_s)
        np.testing.assert_allclose(c.yaws, yaw, rtol=1e-4, atol=1e-3)
        assert math.isclose(c.yaw_variance, var_y, rel_tol=1e-3, abs_tol=1e-4), (c.yaw_variance, var_y)
        assert 0 <= c.selected_index < 128
    # The Path is the selected candidate, in base_link.
    paths = peer.take("trajectory", t0)
    assert paths and paths[-1].header.frame_id == "base_link" and len(paths[-1].poses) == 8
    last = {(c.header.stamp.sec, c.header.stamp.nanosec): c for c in cands}
    p = paths[-1]
    c = last.get((p.header.stamp.sec, p.header.stamp.nanosec))
    if c is not None:
        sel = np.asarray(c.waypoints).reshape(128, 8, 2)[c.selected_index]
        got = np.array([[q.pose.position.x, q.pose.position.y] for q in p.poses])
        np.testing.assert_allclose(got, sel, atol=1e-5)
    mk = peer.take("markers", t0)
    assert mk, "no MarkerArray"
    m = mk[-1].markers
    assert m[0].action == 3 and len(m) == 128 + 2
    assert all(x.header.frame_id == "base_link" and x.type == 4 and len(x.points) == 9 for x in m[1:])
    assert m[-1].ns == "selected"
    sv = [m.data for m in peer.take("speed_variance", t0)]
    assert len(sv) >= 0.8 * n_in
    # The candidates wire format is exactly what rosbags (from msg/*/msg/*.msg) decodes.
    raw = cands[-1].serialize()
    dec = peer.ts.deserialize_cdr(raw, "endfuser_msgs/msg/TrajectoryCandidates")
    assert dec.num_candidates == 128 and math.isclose(dec.speed_variance, cands[-1].speed_variance)
    print(f"{len(cands)} candidate sets for {n_in} frames; latency ms (node-reported) median "
          f"{np.median([c.inference_time_ms for c in cands]):.1f}")


def test_diagnostics_at_1hz(world):
    peer, *_ = world
    t0 = time.monotonic()
    time.sleep(5.2)
    arrs = peer.take("diagnostics", t0)
    assert 4 <= len(arrs) <= 6, f"{len(arrs)} DiagnosticArrays in 5.2 s"
    names = {s.name for s in arrs[-1].status}
    assert names == {"endfuser: inference", "endfuser: inputs", "endfuser: uncertainty"}, names
    assert {s.hardware_id for a in arrs for s in a.status} == {"endfuser"}
    inf, vals = rp.diag_values(arrs[-1], ": inference")
    assert vals["device"] == "cpu" and "latency_ms" in vals and "rate_hz" in vals


def test_brakes_when_lidar_goes_silent_and_recovers(world):
    peer, node, bag, log = world
    stop = []
    # LiDAR for the first second of the bag, then silent while everything else keeps coming.
    def lidar_off_after_1s(k, rel):
        if k == "lidar" and rel >= 1.0:
            if not stop:
                stop.append(time.monotonic())
            return True
        return False

    rp.replay(peer, bag, drop=lidar_off_after_1s)
    t_stop = stop[0]
    controls = [(t, s) for t, s in peer.items("control") if t > t_stop]
    brakes = [t for t, s in controls if s.brake == 1.0 and s.throttle == 0.0]
    assert brakes, "no brake command after the LiDAR went silent"
    # timeout 0.5 s + one 20 Hz control period, plus scheduling slack.
    assert brakes[0] - t_stop <= 0.5 + 0.05 + 0.35, f"first brake {brakes[0] - t_stop:.3f} s after silence"
    diags = [s for t, s in peer.items("diagnostics") if t > t_stop + 1.0]
    st, vals = rp.diag_values(diags[-1], ": inputs")
    assert st.level == 2 and "lidar" in st.message, (st.level, st.message)
    # Recovery: full data again → candidates flow and the inputs status leaves ERROR.
    t1 = time.monotonic()
    rp.replay(peer, bag)
    t_end = time.monotonic()
    time.sleep(0.3)
    assert len(peer.take("candidates", t1)) >= 0.6 * 60
    during = [s for t, s in peer.items("diagnostics") if t1 + 1.5 < t < t_end]
    assert during, "diagnostics while data flowed again"
    st, _ = rp.diag_values(during[-1], ": inputs")
    assert st.level in (0, 1), (st.level, st.message)


def test_malformed_messages_are_counted_and_survived(world):
    peer, node, bag, log = world
    P = peer.msg
    now = time.time_ns()
    hdr = lambda f: peer.header(now, f)  # noqa: E731
    img = lambda **kw: P("sensor_msgs/msg/Image", **{**dict(header=hdr("ego_vehicle/rgb_front"), height=256, width=1024, encoding="bgra8", is_bigendian=0, step=4096, data=bytes(4096 * 256)), **kw})  # noqa: E731
    field = lambda n, o, dt=7: P("sensor_msgs/msg/PointField", name=n, offset=o, datatype=dt, count=1)  # noqa: E731
    xyz = [field("x", 0), field("y", 4), field("z", 8)]
    cloud = lambda **kw: P("sensor_msgs/msg/PointCloud2", **{**dict(header=hdr("ego_vehicle/lidar"), height=1, width=100, fields=xyz, is_bigendian=False, point_step=12, row_step=1200, data=bytes(1200), is_dense=True), **kw})  # noqa: E731
    bad = {
        "camera": [
            img(step=100),                       # wrong step
            img(data=bytes(1000)),               # data shorter than declared
            img(encoding="yuv422"),              # unknown encoding
            img(height=0, width=0, step=0, data=b""),  # zero size
            img(height=100000, width=100000, step=400000, data=b""),  # absurd size
        ],
        "lidar": [
            cloud(fields=xyz[:2]),               # missing z
            cloud(data=bytes(100)),              # shorter than declared
            cloud(fields=[field("x", 0, 2), xyz[1], xyz[2]]),  # x as uint8
            cloud(width=0, row_step=0, data=b""),  # zero size
            cloud(width=10**8, row_step=12 * 10**8, data=b""),  # absurd size
        ],
        "speed": [P("std_msgs/msg/Float32", data=float("nan")), P("std_msgs/msg/Float32", data=float("inf"))],
        "target": [
            P("geometry_msgs/msg/PointStamped", header=hdr("camera_link"), point=P("geometry_msgs/msg/Point", x=1.0, y=0.0, z=0.0)),  # wrong frame
            P("geometry_msgs/msg/PointStamped", header=hdr("base_link"), point=P("geometry_msgs/msg/Point", x=float("nan"), y=0.0, z=0.0)),
        ],
    }
    before = rp.diag_values(peer.take("diagnostics")[-1], ": inputs")[1]
    queue = [(k, m) for k, ms in bad.items() for m in ms]

    def inject(i):
        if i % 2 == 0 and queue:
            k, m = queue.pop(0)
            peer.writers[k].write(m)

    t0 = time.monotonic()
    rp.replay(peer, bag, inject=inject)
    while queue:
        k, m = queue.pop(0)
        peer.writers[k].write(m)
    time.sleep(2.2)
    assert node.poll() is None, "the node died:\n" + "".join(log[-30:])
    assert len(peer.take("candidates", t0)) >= 0.6 * 60, "kept publishing during the malformed matrix"
    after = rp.diag_values(peer.take("diagnostics")[-1], ": inputs")[1]
    key = {"camera": "camera", "lidar": "lidar", "speed": "speed", "target": "target_point"}
    for k, ms in bad.items():
        n_before = int(before.get(f"malformed_{key[k]}", 0))
        n_after = int(after.get(f"malformed_{key[k]}", 0))
        assert n_after - n_before == len(ms), f"{k}: {n_after - n_before} counted of {len(ms)} sent ({after})"


def set_param(name, value):
    return rp.ros2_param("set", name, value)


def test_dynamic_parameters_through_parameter_services(world):
    """rcl_interfaces/SetParameters (as `ros2 param set` sends it) changes N, λ and the rule while running, and each
    accepted set is announced on /parameter_events."""
    peer, node, bag, log = world
    events = peer.reader("/parameter_events", "rcl_interfaces/msg/ParameterEvent", rp.reliable(100))
    time.sleep(1.0)
    for name, value in [("num_candidates", 64), ("safety_rule", "true"), ("safety_lambda", 0.25)]:
        ok, r = set_param(name, value)
        assert ok, r
    ok, r = set_param("ddim_steps", 0)
    assert not ok and "ddim_steps" in r["results"][0]["reason"], "invalid values are rejected with a reason"
    got = rp.valid(events.take(N=100))
    changed = [(p.name, p.value.integer_value, p.value.double_value) for e in got if e.node == "/endfuser" for p in e.changed_parameters]
    assert [c[0] for c in changed] == ["num_candidates", "safety_rule", "safety_lambda"], changed
    assert changed[0][1] == 64 and math.isclose(changed[2][2], 0.25), changed
    t0 = time.monotonic()
    rp.replay(peer, bag)
    cands = peer.take("candidates", t0)[5:]
    assert cands and all(c.num_candidates == 64 and len(c.waypoints) == 64 * 16 for c in cands)
    assert all(c.safety_rule_enabled and math.isclose(c.safety_lambda, 0.25, rel_tol=1e-6) for c in cands)
    assert all(c.safety_brake == (c.speed_variance > 0.25) for c in cands), "the rule fires exactly above λ"
    assert all(c.ddim_steps == 2 for c in cands)
    for name, value in [("num_candidates", 128), ("safety_rule", "false")]:
        assert set_param(name, value)[0]
