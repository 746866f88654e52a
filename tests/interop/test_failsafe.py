"""Fail-safe behaviour of the endfuser node against an independent Cyclone DDS peer, in its own network namespace:
a stalled planner, inference errors and panics, SIGTERM, a stalled subscriber, parameter abuse and the
malformed-input matrix. Faults are injected through the node's TEST ONLY topic (`test_only.fault_injection`).

Every fault test asserts the invariant: once the first brake after the fault is out, no control that is not a
full brake follows while the fault lasts. Controls from a plan carry the sensor stamp of their frame; the gate's
brakes carry the node's clock, so a control can be traced to its frame.
"""
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from cyclonedds.domain import DomainParticipant

import ros_peer as rp
from ros_peer import Stream, assert_only_brakes, controls, inference_diag, inject, is_brake, key, latest_diag, planned

pytestmark = pytest.mark.skipif(not rp.in_own_netns(), reason="DDS tests run only inside their own network namespace")

PLAN_TIMEOUT = 0.3
CONTROL_PERIOD = 0.05


def start(peer, *args):
    return rp.start_node_ready(peer, "-p", "init_random_preset:=lite", "-p", "safety_rule:=false", "-p", "torch_threads:=1",
                               "-p", "expected_rate_hz:=10.0", "-p", f"plan_timeout_s:={PLAN_TIMEOUT}", *args)


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    peer = rp.Peer(tmp_path_factory.mktemp("failsafe"))
    peer.add_fault_writer()
    node, log = start(peer, "-p", "test_only.fault_injection:=true", "-p", "limits.camera_max_pixels:=300000", "-p", "limits.lidar_max_points:=40000")
    yield peer, node, log
    rp.stop_node(node)
    peer.running = False


def test_a_stalled_planner_brakes_within_the_deadline_and_recovers(rig):
    peer, node, log = rig
    with Stream(peer) as s:
        time.sleep(2.0)
        assert planned(s, controls(peer, time.monotonic() - 1.0)), "driving from plans before the stall:\n" + "".join(log[-20:])
        t_inj = time.monotonic()
        inject(peer, "stall 2.0")
        time.sleep(4.0)
    gate = [(t, c) for t, c in controls(peer, t_inj) if (t, c) not in planned(s, controls(peer, t_inj))]
    brakes = [t for t, c in gate if is_brake(c)]
    assert brakes, "no brake during the stall"
    first = brakes[0]
    # The stall starts with the next frame (≤ 0.1 s at 10 Hz); its predecessor's plan expires PLAN_TIMEOUT after its
    # sensor data, and the control loop sees that within one period. 0.25 s of slack for scheduling on two cores.
    assert first - t_inj <= 0.1 + PLAN_TIMEOUT + CONTROL_PERIOD + 0.25, f"first brake {first - t_inj:.3f} s after the stall began"
    # From the latest moment the predecessor's plan can expire, only brakes (a tick may brake for a slow frame before
    # the stall, and that frame's plan then still drive, on a loaded machine).
    start = max(first, t_inj + 0.1 + PLAN_TIMEOUT + CONTROL_PERIOD)
    during = controls(peer, start, t_inj + 2.0)
    assert_only_brakes(during, "stall")
    assert len(during) >= 0.7 * (t_inj + 2.0 - start) / CONTROL_PERIOD, f"{len(during)} brakes: the control loop brakes every period"
    diags = inference_diag(peer, first + 0.5, t_inj + 2.0)
    assert diags and all(st.level == 2 for st, _ in diags), [st.message for st, _ in diags]
    assert any("plan stale" in st.message and "inference busy" in st.message for st, _ in diags), [st.message for st, _ in diags]
    resumed = planned(s, controls(peer, t_inj + 2.6))
    assert len(resumed) >= 5, "normal control resumes with fresh plans"
    print(f"stall: first brake {1e3 * (first - t_inj):.0f} ms after injection; {len(during)} brakes during the stall")


@pytest.mark.parametrize("fault,counter", [("error", "frames_failed"), ("panic", "inference_panics")])
def test_inference_errors_and_panics_brake_and_recover(rig, fault, counter):
    peer, node, log = rig
    n_bad = 15
    with Stream(peer) as s:
        time.sleep(1.5)
        before = int(latest_diag(peer, ": inference")[1][counter])
        t_inj = time.monotonic()
        i_inj = len(s.sent)
        inject(peer, f"{fault} {n_bad}")
        time.sleep(n_bad / 10.0 + 2.5)
    assert node.poll() is None, "the node died:\n" + "".join(log[-30:])
    after_inj = controls(peer, t_inj)
    stamp_index = {k: i for i, (_, k) in enumerate(s.sent)}
    brakes = [t for t, c in after_inj if is_brake(c) and key(c.header.stamp) not in stamp_index]
    assert brakes, f"no brake after injected {fault}s"
    # The n_bad frames taken after the fault arrives fail, and none of them drives. The fault reaches the node
    # asynchronously: the failing run starts within a few frames of i_inj (a frame sent just before the injection may
    # be taken after it), and frames taken before it drive (on a loaded machine a tick may brake for one of them
    # first). So the frames that drove, by index, leave a gap of at least n_bad that starts near i_inj; between the
    # last plan before it and the first after, only brakes.
    driven = sorted({stamp_index[key(c.header.stamp)] for _, c in controls(peer) if key(c.header.stamp) in stamp_index})
    gaps = [(b - a - 1, a, b) for a, b in zip(driven, driven[1:]) if i_inj - 4 <= a <= i_inj + 2]
    assert gaps, f"control resumes after the faults; frames that drove (from the injection): {[i - i_inj for i in driven]}"
    width, a, b = max(gaps)
    assert width >= n_bad, f"frames that drove (from the injection): {[i - i_inj for i in driven]}; {n_bad} were to fail"
    ka, kb = {k for k, i in stamp_index.items() if i <= a}, {k for k, i in stamp_index.items() if i == b}
    first_ok = min(t for t, c in after_inj if key(c.header.stamp) in kb)
    last_before = max([t_inj] + [t for t, c in after_inj if key(c.header.stamp) in ka])
    gap = [(t, c) for t, c in controls(peer, last_before + 1e-6, first_ok - 1e-6)]
    assert [t for t, c in gap if is_brake(c)], f"no brake while the {fault}s lasted"
    assert_only_brakes(gap, fault)
    time.sleep(1.2)
    now = int(latest_diag(peer, ": inference")[1][counter])
    assert now - before == n_bad, f"{counter}: {now - before} of {n_bad}"
    msgs = [st.message for st, _ in inference_diag(peer, t_inj + 0.5, t_inj + n_bad / 10.0)]
    assert any("inference failed" in m for m in msgs), msgs
    print(f"{fault}: first brake {1e3 * (brakes[0] - t_inj):.0f} ms after injection, recovery {first_ok - t_inj:.2f} s")


def test_parameter_abuse_is_refused_and_changes_nothing(rig):
    peer, node, log = rig
    cases = [
        ("num_candidates", 300000), ("num_candidates", 2000000000), ("num_candidates", 1), ("num_candidates", "64.0"),
        ("num_candidates", "'64'"), ("num_candidates", "!notset"), ("ddim_steps", -1), ("eta", ".nan"), ("eta", ".inf"),
        ("selection", "best"), ("weights", "/tmp/x.safetensors"), ("device", "cuda"), ("safety_lambda", "10.0"),
        ("plan_timeout_s", "5.0"), ("input_timeout_s", "100.0"), ("no_such_parameter", 1),
    ]
    with Stream(peer) as s:
        time.sleep(1.0)
        refused0 = int(latest_diag(peer, ": inference")[1]["parameter_sets_refused"])
        t0 = time.monotonic()
        for name, value in cases:
            ok, r = rp.ros2_param("set", name, value)
            assert not ok and name in r["results"][0]["reason"], (name, value, r)
        ok, r = rp.ros2_param("set", "num_candidates", 64, "ddim_steps", 0)
        assert not ok and all(not x["successful"] for x in r["results"]), r
        ok, r = rp.ros2_param("set-atomically", "num_candidates", 64, "ddim_steps", 0)
        assert not ok and "ddim_steps" in r["reason"], r
        t1 = time.monotonic()
        time.sleep(1.5)
    assert node.poll() is None
    ok, r = rp.ros2_param("get", "num_candidates", "ddim_steps", "eta", "selection", "safety_lambda", "plan_timeout_s")
    assert r["values"] == ["Integer(128)", "Integer(2)", "Double(0.0)", 'String("random")', "Double(0.4)", f"Double({PLAN_TIMEOUT})"], r
    ok, d = rp.ros2_param("describe", "num_candidates", "safety_lambda", "weights")
    n, lam, w = d["descriptors"]
    assert n["integer_range"] == [[2, 1024]] and not n["read_only"]
    assert lam["floating_point_range"] == [[0.0, 100.0]] and lam["read_only"], "safety parameters are locked by default"
    assert w["read_only"]
    cands = peer.take("candidates", t0)
    assert cands and all(c.num_candidates == 128 and c.ddim_steps == 2 for c in cands)
    frames = [k for t, k in s.sent if t0 <= t <= t1]
    drove = planned(s, controls(peer, t0, t1))
    assert len(drove) >= 0.8 * len(frames), f"{len(drove)} planned controls for {len(frames)} frames during the abuse"
    refused = int(latest_diag(peer, ": inference")[1]["parameter_sets_refused"]) - refused0
    assert refused == len(cases) + 2, refused
    print(f"parameter abuse: {len(cases) + 2} refused, {len(drove)} planned controls for {len(frames)} frames meanwhile")


STALLED_READER = """
import sys, time
sys.path.insert(0, sys.argv[2])
import ros_peer as rp
from pathlib import Path
peer = rp.Peer(Path(sys.argv[1]))
while not peer.take("markers"):
    time.sleep(0.05)
print("matched", flush=True)
time.sleep(600)
"""


def control_latency(s, cs):
    sent = {k: t for t, k in s.sent}
    return np.array([t - sent[key(c.header.stamp)] for t, c in cs if key(c.header.stamp) in sent]) * 1e3


def test_a_stalled_reliable_subscriber_does_not_delay_control(rig, tmp_path):
    """A second Cyclone peer subscribes reliably to every output (markers, candidates, control, ...), then hangs.
    Control to the first peer keeps its rate (latencies printed). (With keep-last history a reliable writer does not wait
    for a hung reader's acknowledgements, so the node's publishers do not block; the side outputs run on their own
    thread in any case, so even a blocking one could not hold up control.)"""
    peer, node, log = rig
    with Stream(peer) as s:
        time.sleep(1.0)
        t0 = time.monotonic()
        time.sleep(6.0)
        t1 = time.monotonic()
        side0 = float(latest_diag(peer, ": inference")[1]["side_publish_ms_p95"])
        # A reliable subscriber that hangs: a Cyclone peer in its own process, stopped (SIGSTOP) once it has
        # matched and received markers, so it never reads or acknowledges again.
        stalled = subprocess.Popen([sys.executable, "-c", STALLED_READER, str(tmp_path), str(Path(rp.__file__).parent)], stdout=subprocess.PIPE, text=True, env=os.environ.copy())
        try:
            assert stalled.stdout.readline().strip() == "matched"
            stalled.send_signal(signal.SIGSTOP)
            time.sleep(2.0)
            t2 = time.monotonic()
            time.sleep(6.0)
            t3 = time.monotonic()
            time.sleep(1.2)
            side1 = float(latest_diag(peer, ": inference")[1]["side_publish_ms_p95"])
        finally:
            stalled.kill()
            stalled.wait()
    base, stall = planned(s, controls(peer, t0, t1)), planned(s, controls(peer, t2, t3))
    fb, fs = [k for t, k in s.sent if t0 <= t <= t1], [k for t, k in s.sent if t2 <= t <= t3]
    lb, ls = control_latency(s, base), control_latency(s, stall)
    print(f"control without / with a hung reliable subscriber: {len(base)}/{len(fb)} vs {len(stall)}/{len(fs)} frames; "
          f"latency p50 {np.median(lb):.1f} / {np.median(ls):.1f} ms, p95 {np.percentile(lb, 95):.1f} / {np.percentile(ls, 95):.1f} ms; "
          f"side-output publish p95 {side0:.1f} -> {side1:.1f} ms")
    # A publisher blocked on the hung reader would hold up every later output, and most frames would lose their
    # control. The rates and latencies above are printed, not compared closely: two busy cores scatter the planned
    # share by ten points between runs, and this Python peer's receive times by most of a second (a benchmark's
    # numbers, not a test's). What is asserted is that control keeps most of its rate.
    assert len(stall) / len(fs) >= 0.5 * len(base) / len(fb), "control keeps its rate"


def test_malformed_matrix_each_class_counted(rig, tmp_path):
    """One message per class; each class counter in diagnostics moves by exactly one, and the node lives on."""
    peer, node, log = rig
    P = peer.msg
    now = time.time_ns()
    hdr = lambda f, ns=now: peer.header(ns, f)  # noqa: E731
    img = lambda **kw: P("sensor_msgs/msg/Image", **{**dict(header=hdr("ego_vehicle/rgb_front"), height=4, width=8, encoding="bgra8", is_bigendian=0, step=32, data=bytes(128)), **kw})  # noqa: E731
    fld = lambda n, o, dt=7: P("sensor_msgs/msg/PointField", name=n, offset=o, datatype=dt, count=1)  # noqa: E731
    xyz = [fld("x", 0), fld("y", 4), fld("z", 8)]
    cloud = lambda **kw: P("sensor_msgs/msg/PointCloud2", **{**dict(header=hdr("ego_vehicle/lidar"), height=1, width=100, fields=xyz, is_bigendian=False, point_step=12, row_step=1200, data=bytes(1200), is_dense=True), **kw})  # noqa: E731
    pt = lambda x=20.0, y=1.0, z=0.0: P("geometry_msgs/msg/Point", x=x, y=y, z=z)  # noqa: E731
    ps = lambda f="map", x=1.0: P("geometry_msgs/msg/PoseStamped", header=hdr(f), pose=P("geometry_msgs/msg/Pose", position=pt(x), orientation=P("geometry_msgs/msg/Quaternion", x=0.0, y=0.0, z=0.0, w=1.0)))  # noqa: E731
    path = lambda f="map", poses=None: P("nav_msgs/msg/Path", header=hdr(f), poses=[ps()] if poses is None else poses)  # noqa: E731
    cov = [0.0] * 36

    def odom(x=1.0, q=(0.0, 0.0, 0.0, 1.0), v=2.0):
        pose = P("geometry_msgs/msg/Pose", position=pt(x), orientation=P("geometry_msgs/msg/Quaternion", x=q[0], y=q[1], z=q[2], w=q[3]))
        tw = P("geometry_msgs/msg/Twist", linear=P("geometry_msgs/msg/Vector3", x=v, y=0.0, z=0.0), angular=P("geometry_msgs/msg/Vector3", x=0.0, y=0.0, z=0.0))
        return P("nav_msgs/msg/Odometry", header=hdr("map"), child_frame_id="base_link", pose=P("geometry_msgs/msg/PoseWithCovariance", pose=pose, covariance=cov),
                 twist=P("geometry_msgs/msg/TwistWithCovariance", twist=tw, covariance=cov))

    rel = rp.reliable(50)
    # The node's route subscription is transient-local (latched), which a volatile writer does not match.
    latched = rp.reliable(50, latched=True)
    extra = {
        "route": ("/carla/ego_vehicle/waypoints", "nav_msgs/msg/Path"),
        "odometry": ("/carla/ego_vehicle/odometry", "nav_msgs/msg/Odometry"),
    }
    writers = dict(peer.writers)
    for k, (n, ty) in extra.items():
        writers[k] = peer.writer(n, ty, latched if k == "route" else rel)
    # Undecodable: the same DDS type names with a truncated layout, from a second participant.
    rogue = DomainParticipant(0)
    undecodable = {}
    # (A Float32 is 4 bytes, which Cyclone's padding of a 1-byte payload provides: speed cannot be made undecodable.)
    for k, (n, ty) in {**rp.TOPICS, **extra}.items():
        if k == "speed":
            continue
        pkg, _, name = ty.split("/")
        cls = rp.undecodable_type(f"{pkg}::msg::dds_::{name}_")
        undecodable[k] = (rp.dds_writer(rogue, n, cls, latched if k == "route" else rel), cls)

    matrix = [
        ("camera", "unknown_encoding", img(encoding="yuv422")),
        ("camera", "step_too_small", img(step=8)),
        ("camera", "data_too_short", img(data=bytes(10))),
        ("camera", "zero_size", img(height=0, width=0, step=0, data=b"")),
        ("camera", "too_large", img(width=9000, height=1, step=36000, data=b"")),
        ("camera", "over_cap", img(width=1024, height=512, step=4096, data=bytes(4096 * 512))),
        ("camera", "bad_flag", img(is_bigendian=7)),
        ("camera", "bad_stamp", img(header=P("std_msgs/msg/Header", stamp=P("builtin_interfaces/msg/Time", sec=1, nanosec=2_000_000_000), frame_id="cam"))),
        ("lidar", "missing_field", cloud(fields=xyz[:2])),
        ("lidar", "unsupported_field_type", cloud(fields=[fld("x", 0, 2), xyz[1], xyz[2]])),
        ("lidar", "field_out_of_bounds", cloud(fields=[xyz[0], xyz[1], fld("z", 10)])),
        ("lidar", "data_too_short", cloud(data=bytes(100))),
        ("lidar", "step_too_small", cloud(row_step=12)),
        ("lidar", "zero_size", cloud(width=0, row_step=0, data=b"")),
        ("lidar", "zero_point_step", cloud(point_step=0)),
        ("lidar", "over_cap", cloud(width=50000, row_step=600000, data=bytes(600000))),
        ("lidar", "frame_id", cloud(header=hdr("velodyne"))),   # neither lidar.frame_id nor placed by /tf
        ("camera", "frame_id", img(header=hdr(""))),
        ("speed", "non_finite", P("std_msgs/msg/Float32", data=float("nan"))),
        ("speed", "out_of_range", P("std_msgs/msg/Float32", data=500.0)),
        ("target", "non_finite", P("geometry_msgs/msg/PointStamped", header=hdr("base_link"), point=pt(x=float("inf")))),
        ("target", "unknown_frame", P("geometry_msgs/msg/PointStamped", header=hdr("camera_link"), point=pt())),
        ("target", "out_of_range", P("geometry_msgs/msg/PointStamped", header=hdr("base_link"), point=pt(x=1e6))),
        ("route", "unknown_frame", path(f="base_link")),
        ("route", "empty", path(poses=[])),
        ("route", "non_finite", path(poses=[ps(x=float("nan"))])),
        ("odometry", "non_finite", odom(x=float("nan"))),
        ("odometry", "bad_quaternion", odom(q=(0.0, 0.0, 0.0, 0.5))),
        ("odometry", "out_of_range", odom(v=-1e4)),
    ]
    topic_name = {"target": "target_point"}
    time.sleep(2.0)  # discovery of the new writers
    before = latest_diag(peer, ": inputs")[1]
    for k, cls, m in matrix:
        writers[k].write(m)
        time.sleep(0.05)
    for k, (w, cls) in undecodable.items():
        w.write(cls(b=1))
        time.sleep(0.05)
    time.sleep(2.5)
    assert node.poll() is None, "the node died:\n" + "".join(log[-30:])
    after = latest_diag(peer, ": inputs")[1]
    expected = [(topic_name.get(k, k), cls) for k, cls, _ in matrix] + [(topic_name.get(k, k), "undecodable") for k in undecodable]
    moved = {kk: int(after.get(kk, 0)) - int(before.get(kk, 0)) for kk in after if kk.startswith("malformed.")}
    missing = [f"{t}.{c}" for t, c in expected if moved.get(f"malformed.{t}.{c}", 0) != 1]
    assert not missing, f"classes not counted exactly once: {missing}; moved: {moved}"
    assert len(set(expected)) >= 25, len(set(expected))
    print(f"malformed matrix: {len(set(expected))} classes, each counted once")
