"""The endfuser node against independent ROS 2 peers: Cyclone DDS for transport, rosbags for the bag and for the
message definitions (built from msg/*.msg), numpy for Algorithm 1.

Run it only inside its own network namespace (launch_scripts/test.sh does `unshare -n`); both sides are also
configured for loopback-only discovery.
"""
import json
import math
import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from cyclonedds.core import Policy, Qos
from cyclonedds.domain import DomainParticipant
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin, Writer

import ros_types as rt

ROOT = Path(__file__).resolve().parents[2]
NODE = ROOT / "target" / "release" / "endfuser_node"
RATE_HZ = 10.0
CYCLONE_XML = """<CycloneDDS xmlns="https://cdds.io/config"><Domain Id="any"><General>
  <Interfaces><NetworkInterface address="127.0.0.1"/></Interfaces><AllowMulticast>false</AllowMulticast>
  <MaxMessageSize>{max_msg}B</MaxMessageSize><FragmentSize>{frag}B</FragmentSize></General>
  <Discovery><ParticipantIndex>auto</ParticipantIndex><MaxAutoParticipantIndex>32</MaxAutoParticipantIndex>
  <Peers><Peer address="127.0.0.1"/></Peers></Discovery></Domain></CycloneDDS>"""

TOPICS = {
    "camera": ("/carla/ego_vehicle/rgb_front/image", "sensor_msgs/msg/Image"),
    "lidar": ("/carla/ego_vehicle/lidar", "sensor_msgs/msg/PointCloud2"),
    "speed": ("/carla/ego_vehicle/speedometer", "std_msgs/msg/Float32"),
    "target": ("/endfuser/target_point", "geometry_msgs/msg/PointStamped"),
}
OUTPUTS = {
    "candidates": ("/endfuser/candidates", "endfuser_msgs/msg/TrajectoryCandidates"),
    "trajectory": ("/endfuser/trajectory", "nav_msgs/msg/Path"),
    "cmd_vel": ("/endfuser/cmd_vel", "geometry_msgs/msg/Twist"),
    "control": ("/endfuser/vehicle_control", "endfuser_msgs/msg/VehicleControl"),
    "speed_variance": ("/endfuser/speed_variance", "std_msgs/msg/Float32"),
    "markers": ("/endfuser/markers", "visualization_msgs/msg/MarkerArray"),
    "diagnostics": ("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray"),
}


def in_own_netns():
    """True when the only interface is loopback (the networking rule)."""
    import socket

    return [name for _, name in socket.if_nameindex()] == ["lo"]


pytestmark = pytest.mark.skipif(not in_own_netns(), reason="DDS tests run only inside their own network namespace")


class Peer:
    """A Cyclone DDS participant with writers for the node's inputs and readers collecting every output."""

    def __init__(self, tmp):
        # Cyclone's defaults (1344-byte fragments) for the tests; the benchmark can raise them.
        frag = int(os.environ.get("ENDFUSER_BENCH_FRAGMENT", "1344"))
        (tmp / "cyclone.xml").write_text(CYCLONE_XML.format(frag=frag, max_msg=max(14720, frag + 256)))
        os.environ["CYCLONEDDS_URI"] = f"file://{tmp / 'cyclone.xml'}"
        self.ts = rt.typestore()
        self.T = rt.IdlTypes(self.ts)
        self.dp = DomainParticipant(0)
        rel = Qos(Policy.Reliability.Reliable(duration(seconds=1)), Policy.History.KeepLast(10))
        self.writers = {k: DataWriter(self.dp, Topic(self.dp, "rt" + n, self.T.get(ty)), rel) for k, (n, ty) in TOPICS.items()}
        self.got = {k: [] for k in OUTPUTS}
        self.lock = threading.Lock()
        rel_in = Qos(Policy.Reliability.Reliable(duration(seconds=1)), Policy.History.KeepLast(100))
        self.readers = {k: DataReader(self.dp, Topic(self.dp, "rt" + n, self.T.get(ty)), rel_in) for k, (n, ty) in OUTPUTS.items()}
        self.running = True
        self.thread = threading.Thread(target=self._poll, daemon=True)
        self.thread.start()

    def _poll(self):
        while self.running:
            for k, r in self.readers.items():
                for s in r.take(N=100):
                    if type(s).__name__ == "InvalidSample":
                        continue
                    with self.lock:
                        self.got[k].append((time.monotonic(), s))
            time.sleep(0.005)

    def take(self, key, since=0.0):
        with self.lock:
            return [s for t, s in self.got[key] if t >= since]

    def msg(self, typename, **kw):
        return self.T.get(typename)(**kw)

    def header(self, stamp_ns, frame):
        return self.msg("std_msgs/msg/Header", stamp=self.msg("builtin_interfaces/msg/Time", sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9), frame_id=frame)


def to_idl(T, typename, obj):
    """A rosbags message object → the generated Cyclone class, field by field."""
    _, fields = T.ts.fielddefs[typename]
    kw = {}
    for name, (kind, arg) in fields:
        v = getattr(obj, name)
        if kind == rt.Nodetype.NAME:
            v = to_idl(T, arg, v)
        elif kind in (rt.Nodetype.SEQUENCE, rt.Nodetype.ARRAY):
            sub = arg[0]
            if sub == (rt.Nodetype.BASE, ("uint8", 0)):
                v = bytes(np.asarray(v, dtype=np.uint8))
            elif sub[0] == rt.Nodetype.NAME:
                v = [to_idl(T, sub[1], x) for x in v]
            else:
                v = [x.item() if hasattr(x, "item") else x for x in v]
        kw[name] = v
    return T.get(typename)(**kw)


def make_bag(ts, path, seconds, t0_ns):
    """A rosbag2 (MCAP) of carla-ros-bridge-shaped sensor streams: bgra8 camera, 16-byte-point LiDAR, speed, target."""
    M = ts.types
    rng = np.random.default_rng(0)
    h, w = 256, 1024
    img = np.zeros((h, w, 4), np.uint8)
    img[: h // 2] = (230, 170, 120, 255)
    img[h // 2:] = (90, 90, 95, 255)
    img[h // 2 - 14: h // 2 + 10, 282:392] = (30, 30, 200, 255)  # a car, left of centre
    n = 30000
    ang = rng.uniform(0, 2 * np.pi, n)
    rad = rng.uniform(3, 40, n)
    pts = np.stack([rad * np.cos(ang), rad * np.sin(ang), np.full(n, -2.5), np.full(n, 0.3)], 1).astype(np.float32)
    pts[:1500, :3] = np.stack([np.full(1500, 9.8), rng.uniform(1.6, 3.4, 1500), rng.uniform(-2.4, -0.9, 1500)], 1)
    fields = [M["sensor_msgs/msg/PointField"](name=c, offset=4 * i, datatype=7, count=1) for i, c in enumerate("xyz")]
    fields.append(M["sensor_msgs/msg/PointField"](name="intensity", offset=12, datatype=7, count=1))
    T_ = M["builtin_interfaces/msg/Time"]
    Hd = M["std_msgs/msg/Header"]
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as wr:
        conns = {k: wr.add_connection(TOPICS[k][0], TOPICS[k][1], typestore=ts) for k in TOPICS}
        for i in range(int(seconds * RATE_HZ)):
            t = t0_ns + int(i * 1e9 / RATE_HZ)
            hdr = lambda f: Hd(stamp=T_(sec=t // 10**9, nanosec=t % 10**9), frame_id=f)  # noqa: E731
            msgs = {
                "camera": M["sensor_msgs/msg/Image"](header=hdr("ego_vehicle/rgb_front"), height=h, width=w, encoding="bgra8", is_bigendian=0, step=4 * w, data=img.reshape(-1)),
                "lidar": M["sensor_msgs/msg/PointCloud2"](header=hdr("ego_vehicle/lidar"), height=1, width=n, fields=fields, is_bigendian=False, point_step=16, row_step=16 * n, data=pts.view(np.uint8).reshape(-1), is_dense=True),
                "speed": M["std_msgs/msg/Float32"](data=4.0),
                "target": M["geometry_msgs/msg/PointStamped"](header=hdr("base_link"), point=M["geometry_msgs/msg/Point"](x=25.0, y=2.0, z=0.0)),
            }
            for k, m in msgs.items():
                wr.write(conns[k], t, ts.serialize_cdr(m, TOPICS[k][1]))


def replay(peer, bag, inject=None, drop=None):
    """Publish the bag at its recorded rate, the way an rclpy replay harness would. Returns camera stamps sent.
    `inject(n)` runs after the n-th camera frame; `drop(topic_key, seconds_into_bag)` returning True withholds a message."""
    sent = []
    with AnyReader([bag], default_typestore=peer.ts) as r:
        start_wall, start_bag = time.monotonic(), None
        topic_key = {v[0]: k for k, v in TOPICS.items()}
        for conn, t, raw in r.messages():
            start_bag = start_bag or t
            rel = (t - start_bag) / 1e9
            delay = rel - (time.monotonic() - start_wall)
            if delay > 0:
                time.sleep(delay)
            k = topic_key[conn.topic]
            if drop and drop(k, rel):
                continue
            m = to_idl(peer.T, conn.msgtype, r.deserialize(raw, conn.msgtype))
            peer.writers[k].write(m)
            if k == "camera":
                sent.append((m.header.stamp.sec, m.header.stamp.nanosec))
                if inject:
                    inject(len(sent))
    return sent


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


def diag_values(arr, suffix):
    for s in arr.status:
        if s.name.endswith(suffix):
            return s, {kv.key: kv.value for kv in s.values}
    raise AssertionError(f"no status *{suffix}")


NODE_ENV = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "RUST_LOG": "warn,rustdds=error", "ROS_DISTRO": "jazzy"}


def start_node(*ros_args):
    """The node binary with loopback-only discovery; returns the process and its (growing) log lines."""
    proc = subprocess.Popen([str(NODE), "--ros-args", *ros_args], env={**os.environ, **NODE_ENV},
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    log = []
    threading.Thread(target=lambda: [log.append(line) for line in proc.stdout], daemon=True).start()
    return proc, log


def stop_node(proc):
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(5)
    except subprocess.TimeoutExpired:
        proc.kill()


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("interop")
    peer = Peer(tmp)
    node, log = start_node("--params-file", str(ROOT / "params" / "endfuser.yaml"), "-p", "init_random_preset:=lite",
                           "-p", "safety_rule:=false", "-p", "expected_rate_hz:=10.0", "-p", "torch_threads:=1",
                           "-p", "lock_safety_parameters:=false")
    deadline = time.monotonic() + 30
    while not peer.take("diagnostics") and time.monotonic() < deadline:
        assert node.poll() is None, "node exited:\n" + "".join(log)
        time.sleep(0.1)
    assert peer.take("diagnostics"), "no diagnostics from the node within 30 s:\n" + "".join(log)
    bag = tmp / "sensors"
    make_bag(peer.ts, bag, 6.0, time.time_ns())
    yield peer, node, bag, log
    stop_node(node)
    peer.running = False


def test_candidates_rate_stamps_and_speed_variance(world):
    peer, node, bag, log = world
    t0 = time.monotonic()
    sent = replay(peer, bag)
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
    # The candidates wire format is exactly what rosbags (from msg/*.msg) decodes.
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
    inf, vals = diag_values(arrs[-1], ": inference")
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

    replay(peer, bag, drop=lidar_off_after_1s)
    t_stop = stop[0]
    controls = [(t, s) for t, s in peer_items(peer, "control") if t > t_stop]
    brakes = [t for t, s in controls if s.brake == 1.0 and s.throttle == 0.0]
    assert brakes, "no brake command after the LiDAR went silent"
    # timeout 0.5 s + one 20 Hz control period, plus scheduling slack.
    assert brakes[0] - t_stop <= 0.5 + 0.05 + 0.35, f"first brake {brakes[0] - t_stop:.3f} s after silence"
    diags = [s for t, s in peer_items(peer, "diagnostics") if t > t_stop + 1.0]
    st, vals = diag_values(diags[-1], ": inputs")
    assert st.level == 2 and "lidar" in st.message, (st.level, st.message)
    # Recovery: full data again → candidates flow and the inputs status leaves ERROR.
    t1 = time.monotonic()
    replay(peer, bag)
    t_end = time.monotonic()
    time.sleep(0.3)
    assert len(peer.take("candidates", t1)) >= 0.6 * 60
    during = [s for t, s in peer_items(peer, "diagnostics") if t1 + 1.5 < t < t_end]
    assert during, "diagnostics while data flowed again"
    st, _ = diag_values(during[-1], ": inputs")
    assert st.level in (0, 1), (st.level, st.message)


def peer_items(peer, key):
    with peer.lock:
        return list(peer.got[key])


def test_malformed_messages_are_counted_and_survived(world):
    peer, node, bag, log = world
    P = peer.msg
    now = time.time_ns()
    hdr = lambda f: peer.header(now, f)  # noqa: E731
    img = lambda **kw: P("sensor_msgs/msg/Image", **{**dict(header=hdr("cam"), height=256, width=1024, encoding="bgra8", is_bigendian=0, step=4096, data=bytes(4096 * 256)), **kw})  # noqa: E731
    field = lambda n, o, dt=7: P("sensor_msgs/msg/PointField", name=n, offset=o, datatype=dt, count=1)  # noqa: E731
    xyz = [field("x", 0), field("y", 4), field("z", 8)]
    cloud = lambda **kw: P("sensor_msgs/msg/PointCloud2", **{**dict(header=hdr("lidar"), height=1, width=100, fields=xyz, is_bigendian=False, point_step=12, row_step=1200, data=bytes(1200), is_dense=True), **kw})  # noqa: E731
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
    before = diag_values(peer.take("diagnostics")[-1], ": inputs")[1]
    queue = [(k, m) for k, ms in bad.items() for m in ms]

    def inject(i):
        if i % 2 == 0 and queue:
            k, m = queue.pop(0)
            peer.writers[k].write(m)

    t0 = time.monotonic()
    replay(peer, bag, inject=inject)
    while queue:
        k, m = queue.pop(0)
        peer.writers[k].write(m)
    time.sleep(2.2)
    assert node.poll() is None, "the node died:\n" + "".join(log[-30:])
    assert len(peer.take("candidates", t0)) >= 0.6 * 60, "kept publishing during the malformed matrix"
    after = diag_values(peer.take("diagnostics")[-1], ": inputs")[1]
    key = {"camera": "camera", "lidar": "lidar", "speed": "speed", "target": "target_point"}
    for k, ms in bad.items():
        n_before = int(before.get(f"malformed_{key[k]}", 0))
        n_after = int(after.get(f"malformed_{key[k]}", 0))
        assert n_after - n_before == len(ms), f"{k}: {n_after - n_before} counted of {len(ms)} sent ({after})"


def ros2_param(verb, *args, node="/endfuser"):
    """examples/ros2_param: the node's rcl_interfaces services as `ros2 param` calls them. Returns (ok, reply)."""
    exe = ROOT / "target" / "release" / "examples" / "ros2_param"
    r = subprocess.run([str(exe), verb, node, *map(str, args)], env={**os.environ, **NODE_ENV}, capture_output=True, text=True, timeout=60)
    lines = [line for line in r.stdout.splitlines() if line.startswith("{")]
    assert lines, f"no reply from ros2_param {verb} {args}: {r.stdout} {r.stderr}"
    return r.returncode == 0, json.loads(lines[-1])


def set_param(name, value):
    return ros2_param("set", name, value)


def test_dynamic_parameters_through_parameter_services(world):
    """rcl_interfaces/SetParameters (as `ros2 param set` sends it) changes N, λ and the rule while running, and each
    accepted set is announced on /parameter_events."""
    peer, node, bag, log = world
    events = DataReader(peer.dp, Topic(peer.dp, "rt/parameter_events", peer.T.get("rcl_interfaces/msg/ParameterEvent")),
                        Qos(Policy.Reliability.Reliable(duration(seconds=1)), Policy.History.KeepLast(100)))
    time.sleep(1.0)
    for name, value in [("num_candidates", 64), ("safety_rule", "true"), ("safety_lambda", 0.25)]:
        ok, r = set_param(name, value)
        assert ok, r
    ok, r = set_param("ddim_steps", 0)
    assert not ok and "ddim_steps" in r["results"][0]["reason"], "invalid values are rejected with a reason"
    got = [e for e in events.take(N=100) if type(e).__name__ != "InvalidSample"]
    changed = [(p.name, p.value.integer_value, p.value.double_value) for e in got if e.node == "/endfuser" for p in e.changed_parameters]
    assert [c[0] for c in changed] == ["num_candidates", "safety_rule", "safety_lambda"], changed
    assert changed[0][1] == 64 and math.isclose(changed[2][2], 0.25), changed
    t0 = time.monotonic()
    replay(peer, bag)
    cands = peer.take("candidates", t0)[5:]
    assert cands and all(c.num_candidates == 64 and len(c.waypoints) == 64 * 16 for c in cands)
    assert all(c.safety_rule_enabled and math.isclose(c.safety_lambda, 0.25, rel_tol=1e-6) for c in cands)
    assert all(c.safety_brake == (c.speed_variance > 0.25) for c in cands), "the rule fires exactly above λ"
    assert all(c.ddim_steps == 2 for c in cands)
    for name, value in [("num_candidates", 128), ("safety_rule", "false")]:
        assert set_param(name, value)[0]
