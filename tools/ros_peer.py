"""The independent ROS 2 peer of the endfuser node, shared by the demo (launch_scripts/demo_node.py), the
benchmarks (tools/bench_node.py, tools/soak_node.py) and the interop tests (tests/interop/): Cyclone DDS for
transport, rosbags for the bag and for the message definitions, nothing taken from the Rust code.

- Message types: rosbags' typestore (ROS 2 jazzy + msg/<package>/msg/*.msg) gives the field definitions, and Cyclone DDS
  IdlStruct classes with ROS naming (`pkg::msg::dds_::Type_`) are generated from them (`typestore`, `IdlTypes`).
- `Peer`: a domain participant on loopback-only discovery, writers for the node's inputs and a thread collecting
  every output; `writer` / `reader` for further topics, `dds_writer` for other participants.
- The node process: `start_node`, `start_node_ready`, `stop_node`; `ros2_param` for its parameter services.
- Sensor data: `make_bag` (a rosbag2 of carla-ros-bridge-shaped streams), `replay`, and `Stream` (fresh frames
  from a thread).
- Reading outputs: `diag_values`, `latest_diag`, `inference_diag`, `controls`, `planned`, `is_brake`, `key`,
  `wait_for`, `assert_only_brakes`; `undecodable_type` for messages the node cannot decode.

Run it only inside its own network namespace (`unshare -n`, as launch_scripts/test.sh and demo.sh do):
`in_own_netns` says whether this process is in one.
"""
import dataclasses
import json
import os
import signal
import subprocess
import threading
import time
import types
from pathlib import Path

import cyclonedds.idl._machinery as machinery
import cyclonedds.idl.types as t
import numpy as np
from cyclonedds.core import Policy, Qos
from cyclonedds.domain import DomainParticipant
from cyclonedds.idl import IdlStruct
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.base import Nodetype

ROOT = Path(__file__).resolve().parents[1]
NODE = ROOT / "target" / "release" / "endfuser_node"
ENDFUSER = ROOT / "target" / "release" / "endfuser"
ROS2_PARAM = ROOT / "target" / "release" / "examples" / "ros2_param"
RATE_HZ = 10.0
FAULT_TOPIC = "/endfuser/test_only/inject_fault"

# --- message types from the .msg definitions -------------------------------------------------------------------

PRIMS = {
    "bool": bool, "byte": t.uint8, "char": t.uint8, "uint8": t.uint8, "int8": t.int8, "uint16": t.uint16,
    "int16": t.int16, "uint32": t.uint32, "int32": t.int32, "uint64": t.uint64, "int64": t.int64,
    "float32": t.float32, "float64": t.float64, "string": str,
}


def typestore():
    ts = get_typestore(Stores.ROS2_JAZZY)
    add = {}
    # msg/ holds one ament package per folder: endfuser_msgs, and carla_msgs with the one type of carla-ros-bridge's
    # the node publishes (its control).
    for f in sorted(ROOT.glob("msg/*/msg/*.msg")):
        add.update(get_types_from_msg(f.read_text(), f"{f.parent.parent.name}/msg/{f.stem}"))
    ts.register(add)
    return ts


class IdlTypes:
    """Cyclone classes built on demand from the typestore's field definitions."""

    def __init__(self, ts):
        self.ts = ts
        self.classes = {}

    def _field(self, desc):
        kind, arg = desc
        if kind == Nodetype.BASE:
            return PRIMS[arg[0]]
        if kind == Nodetype.NAME:
            return self.get(arg)
        if kind == Nodetype.ARRAY:
            sub, n = arg
            return t.array[self._field(sub), n]
        if kind == Nodetype.SEQUENCE:
            sub, _ = arg
            return t.sequence[self._field(sub)]
        raise ValueError(desc)

    def get(self, name):
        if name in self.classes:
            return self.classes[name]
        _, fields = self.ts.fielddefs[name]
        pkg, _, typ = name.split("/")
        ann = {fname: self._field(desc) for fname, desc in fields}
        if not ann:  # empty messages carry one uint8 on the wire
            ann = {"structure_needs_at_least_one_member": t.uint8}
        cls = types.new_class(typ, (IdlStruct,), {"typename": f"{pkg}::msg::dds_::{typ}_"}, lambda ns: ns.update({"__annotations__": ann}))
        cls = dataclasses.dataclass(cls)
        # uint8[] as bytes: identical wire bytes, ~10× faster than element-wise.
        for fname, desc in fields:
            if desc[0] == Nodetype.SEQUENCE and desc[1][0] == (Nodetype.BASE, ("uint8", 0)):
                cls.__idl__.populate()
                cls.__idl__.v1_machine.members_machines[fname] = machinery.BytesMachine()
                cls.__idl__.v2_machine.members_machines[fname] = machinery.BytesMachine()
        self.classes[name] = cls
        return cls


def undecodable_type(dds_typename):
    """A class with a ROS DDS type name (`pkg::msg::dds_::Type_`) and a one-byte layout: what it writes on that
    type's topic cannot be decoded as the real message."""
    cls = types.new_class("Short", (IdlStruct,), {"typename": dds_typename}, lambda ns: ns.update({"__annotations__": {"b": t.uint8}}))
    return dataclasses.dataclass(cls)


# --- the DDS participant -----------------------------------------------------------------------------------------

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
    "control": ("/carla/ego_vehicle/vehicle_control_cmd", "carla_msgs/msg/CarlaEgoVehicleControl"),
    "speed_variance": ("/endfuser/speed_variance", "std_msgs/msg/Float32"),
    "markers": ("/endfuser/markers", "visualization_msgs/msg/MarkerArray"),
    "diagnostics": ("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray"),
}


def in_own_netns():
    """True when the only interface is loopback (the networking rule)."""
    import socket

    return [name for _, name in socket.if_nameindex()] == ["lo"]


def reliable(depth=10, latched=False):
    """Reliable QoS (1 s blocking), keep-last `depth`; `latched` adds transient-local durability."""
    policies = [Policy.Reliability.Reliable(duration(seconds=1)), Policy.History.KeepLast(depth)]
    if latched:
        policies.append(Policy.Durability.TransientLocal)
    return Qos(*policies)


def best_effort(depth=1):
    return Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(depth))


def dds_writer(dp, topic, cls, qos):
    """A DataWriter of class `cls` on ROS topic `topic` of participant `dp` (the DDS name gets ROS 2's `rt` prefix)."""
    return DataWriter(dp, Topic(dp, "rt" + topic, cls), qos)


def valid(samples):
    """The samples of a `take` that carry data (Cyclone returns InvalidSample for state changes)."""
    return [s for s in samples if type(s).__name__ != "InvalidSample"]


class Peer:
    """A Cyclone DDS participant with writers for the node's inputs and readers collecting every output (a polling
    thread; set `running` false to stop it). Writes its Cyclone config to `tmp`."""

    def __init__(self, tmp):
        # Cyclone's defaults (1344-byte fragments) for the tests; the benchmark can raise them.
        frag = int(os.environ.get("ENDFUSER_BENCH_FRAGMENT", "1344"))
        (tmp / "cyclone.xml").write_text(CYCLONE_XML.format(frag=frag, max_msg=max(14720, frag + 256)))
        os.environ["CYCLONEDDS_URI"] = f"file://{tmp / 'cyclone.xml'}"
        self.ts = typestore()
        self.T = IdlTypes(self.ts)
        self.dp = DomainParticipant(0)
        self.writers = {k: self.writer(n, ty, reliable(10)) for k, (n, ty) in TOPICS.items()}
        self.got = {k: [] for k in OUTPUTS}
        self.lock = threading.Lock()
        self.readers = {k: self.reader(n, ty, reliable(100)) for k, (n, ty) in OUTPUTS.items()}
        self.running = True
        self.thread = threading.Thread(target=self._poll, daemon=True)
        self.thread.start()

    def writer(self, topic, typename, qos):
        """A DataWriter of message type `typename` on ROS topic `topic`."""
        return dds_writer(self.dp, topic, self.T.get(typename), qos)

    def reader(self, topic, typename, qos, listener=None):
        return DataReader(self.dp, Topic(self.dp, "rt" + topic, self.T.get(typename)), qos, listener=listener)

    def add_fault_writer(self):
        """A writer on the node's TEST ONLY fault topic (`test_only.fault_injection:=true`); see `inject`."""
        self.fault_writer = self.writer(FAULT_TOPIC, "std_msgs/msg/String", reliable(10))

    def _poll(self):
        while self.running:
            for k, r in self.readers.items():
                for s in valid(r.take(N=100)):
                    with self.lock:
                        self.got[k].append((time.monotonic(), s))
            time.sleep(0.005)

    def take(self, key, since=0.0):
        """The samples of output `key` received at or after monotonic time `since`."""
        with self.lock:
            return [s for t, s in self.got[key] if t >= since]

    def items(self, key):
        """(monotonic receive time, sample) of every sample of output `key`."""
        with self.lock:
            return list(self.got[key])

    def msg(self, typename, **kw):
        return self.T.get(typename)(**kw)

    def header(self, stamp_ns, frame):
        return self.msg("std_msgs/msg/Header", stamp=self.msg("builtin_interfaces/msg/Time", sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9), frame_id=frame)


# --- the node process --------------------------------------------------------------------------------------------

NODE_ENV = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "RUST_LOG": "warn,rustdds=error", "ROS_DISTRO": "jazzy"}


def start_process(args, env=None):
    """A process with loopback-only discovery (NODE_ENV, then `env`; a None value unsets); returns it and its
    (growing) list of output lines."""
    full = {**os.environ, **NODE_ENV, **(env or {})}
    proc = subprocess.Popen([str(a) for a in args], env={k: v for k, v in full.items() if v is not None},
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    log = []
    threading.Thread(target=lambda: [log.append(line) for line in proc.stdout], daemon=True).start()
    return proc, log


def start_node(*ros_args, env=None):
    """The node binary with loopback-only discovery; returns the process and its (growing) log lines."""
    return start_process([NODE, "--ros-args", *ros_args], env)


def start_node_ready(peer, *ros_args, timeout=30.0, env=None):
    """`start_node`, then wait until `peer` has the node's first /diagnostics; fails (with the node's log) if the
    node exits or stays silent for `timeout` s."""
    node, log = start_node(*ros_args, env=env)
    try:
        deadline = time.monotonic() + timeout
        while not peer.take("diagnostics") and time.monotonic() < deadline:
            assert node.poll() is None, "node exited:\n" + "".join(log)
            time.sleep(0.1)
        assert peer.take("diagnostics"), f"no diagnostics from the node within {timeout:.0f} s:\n" + "".join(log)
        assert node.poll() is None, "node exited:\n" + "".join(log)
    except BaseException:
        # A node that never became ready is the caller's to stop only once returned: stop it here, or it stays on
        # the domain and answers the next test's peers.
        if node.poll() is None:
            node.kill()
            node.wait()
        raise
    return node, log


def stop_node(proc, sig=signal.SIGINT, timeout=5.0):
    """`sig`, then a kill after `timeout` s; the exit code (None if it had to be killed)."""
    proc.send_signal(sig)
    try:
        return proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        return None


def ros2_param(verb, *args, node="/endfuser"):
    """examples/ros2_param: the node's rcl_interfaces services as `ros2 param` calls them. Returns (ok, reply)."""
    r = subprocess.run([str(ROS2_PARAM), verb, node, *map(str, args)], env={**os.environ, **NODE_ENV}, capture_output=True, text=True, timeout=60)
    lines = [line for line in r.stdout.splitlines() if line.startswith("{")]
    assert lines, f"no reply from ros2_param {verb} {args}: {r.stdout} {r.stderr}"
    return r.returncode == 0, json.loads(lines[-1])


def inject(peer, cmd):
    """A fault command on the TEST ONLY topic (`stall 2.0`, `error 15`, `panic 15`); needs `add_fault_writer`."""
    peer.fault_writer.write(peer.msg("std_msgs/msg/String", data=cmd))


# --- sensor data -------------------------------------------------------------------------------------------------

def to_idl(T, typename, obj):
    """A rosbags message object → the generated Cyclone class, field by field."""
    _, fields = T.ts.fielddefs[typename]
    kw = {}
    for name, (kind, arg) in fields:
        v = getattr(obj, name)
        if kind == Nodetype.NAME:
            v = to_idl(T, arg, v)
        elif kind in (Nodetype.SEQUENCE, Nodetype.ARRAY):
            sub = arg[0]
            if sub == (Nodetype.BASE, ("uint8", 0)):
                v = bytes(np.asarray(v, dtype=np.uint8))
            elif sub[0] == Nodetype.NAME:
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


class Stream:
    """Camera (bgra8 1024x256), LiDAR (30k points), speed and target at `hz`, freshly stamped, from a thread.
    `sent` holds (monotonic send time, stamp key) per camera frame."""

    def __init__(self, peer, hz=10.0, image_hw=(256, 1024)):
        self.peer, self.hz = peer, hz
        P = peer.msg
        h, w = image_hw
        img = np.zeros((h, w, 4), np.uint8)
        img[: h // 2] = (230, 170, 120, 255)
        img[h // 2:] = (90, 90, 95, 255)
        self.img = bytes(img.reshape(-1))
        rng = np.random.default_rng(0)
        n = 30000
        ang, rad = rng.uniform(0, 2 * np.pi, n), rng.uniform(3, 40, n)
        pts = np.stack([rad * np.cos(ang), rad * np.sin(ang), np.full(n, -2.5), np.full(n, 0.3)], 1).astype(np.float32)
        self.pts, self.n = bytes(pts.view(np.uint8).reshape(-1)), n
        self.fields = [P("sensor_msgs/msg/PointField", name=c, offset=4 * i, datatype=7, count=1) for i, c in enumerate(["x", "y", "z", "intensity"])]
        self.hw = (h, w)
        self.sent = []
        self.running = False
        self.pause = threading.Event()
        self.skip = set()  # topic keys withheld (e.g. a LiDAR dropout)
        self.last_sent = {}

    def frame(self, ns):
        P, peer = self.peer.msg, self.peer
        h, w = self.hw
        return {
            "camera": P("sensor_msgs/msg/Image", header=peer.header(ns, "ego_vehicle/rgb_front"), height=h, width=w, encoding="bgra8", is_bigendian=0, step=4 * w, data=self.img),
            "lidar": P("sensor_msgs/msg/PointCloud2", header=peer.header(ns, "ego_vehicle/lidar"), height=1, width=self.n, fields=self.fields, is_bigendian=False, point_step=16, row_step=16 * self.n, data=self.pts, is_dense=True),
            "speed": P("std_msgs/msg/Float32", data=4.0),
            "target": P("geometry_msgs/msg/PointStamped", header=peer.header(ns, "base_link"), point=P("geometry_msgs/msg/Point", x=25.0, y=2.0, z=0.0)),
        }

    def _run(self):
        t_next = time.monotonic()
        while self.running:
            if not self.pause.is_set():
                ns = time.time_ns()
                for k, m in self.frame(ns).items():
                    if k not in self.skip:
                        self.peer.writers[k].write(m)
                        self.last_sent[k] = time.monotonic()
                self.sent.append((time.monotonic(), (ns // 10**9, ns % 10**9)))
            t_next += 1.0 / self.hz
            time.sleep(max(0.0, t_next - time.monotonic()))

    def __enter__(self):
        self.running = True
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.running = False
        self.thread.join()


# --- reading the outputs -----------------------------------------------------------------------------------------

def key(stamp):
    """A builtin_interfaces/Time as a hashable (sec, nanosec)."""
    return (stamp.sec, stamp.nanosec)


def is_brake(c):
    """A control that is a full brake (the gate's fail-safe command)."""
    return c.brake == 1.0 and c.throttle == 0.0 and c.steer == 0.0


def controls(peer, t0=0.0, t1=float("inf")):
    """(receive time, CarlaEgoVehicleControl) received within [t0, t1]."""
    return [(t, c) for t, c in peer.items("control") if t0 <= t <= t1]


def planned(stream, cs):
    """The controls that carry the stamp of a frame `stream` sent: those from a plan (the gate's brakes carry the
    node's clock)."""
    stamps = {k for _, k in stream.sent}
    return [(t, c) for t, c in cs if key(c.header.stamp) in stamps]


def diag_values(arr, suffix):
    """The status of a DiagnosticArray whose name ends with `suffix`, and its values as a dict."""
    for s in arr.status:
        if s.name.endswith(suffix):
            return s, {kv.key: kv.value for kv in s.values}
    raise AssertionError(f"no status *{suffix}")


def inference_diag(peer, t0, t1=float("inf")):
    return [diag_values(a, ": inference") for t, a in peer.items("diagnostics") if t0 <= t <= t1]


def latest_diag(peer, suffix):
    return diag_values(peer.take("diagnostics")[-1], suffix)


def next_diag(peer, suffix, since, timeout=3.0):
    """The first diagnostics received at or after monotonic time `since` (waiting up to `timeout` s for it). At
    1 Hz, the newest one received after a sleep may have been computed before the event the test waits on."""
    wait_for(lambda: peer.take("diagnostics", since), timeout, f"diagnostics after t={since:.3f}")
    return diag_values(peer.take("diagnostics", since)[0], suffix)


def wait_for(pred, timeout, what):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def assert_only_brakes(cs, what):
    """The fail-safe invariant: every control in `cs` is a full brake."""
    bad = [(t, c) for t, c in cs if not is_brake(c)]
    assert not bad, f"{what}: {len(bad)} non-brake controls while the fault lasted, first {bad[0][1]}"


CYCLONE_CLIENT = 0x0123_4567_89AB_CDEF


def cyclone_srv_type(pkg, name, fields):
    """`<pkg>::srv::dds_::<name>_` with rmw_cyclonedds's header members (client id, sequence number) in front of
    `fields`; an empty request keeps ROS 2's one placeholder byte."""
    ann = {"client_id": t.uint64, "seq": t.int64, **(fields or {"structure_needs_at_least_one_member": t.uint8})}
    cls = types.new_class(name, (IdlStruct,), {"typename": f"{pkg}::srv::dds_::{name}_"}, lambda ns: ns.update({"__annotations__": ann}))
    return dataclasses.dataclass(cls)


class CycloneClient:
    """A ROS 2 service client in rmw_cyclonedds's request/reply format, built on Cyclone DDS directly: the header
    goes before the request and comes back before the reply, and no related sample identity travels with the sample.
    `service` is the node's (e.g. get_parameters), `ty` its type name when it differs from the service's."""

    def __init__(self, peer, service, req_fields, resp_fields, pkg="rcl_interfaces", ty=None, node="/endfuser"):
        ty = ty or "".join(w.capitalize() for w in service.split("_"))
        self.Req = cyclone_srv_type(pkg, f"{ty}_Request", req_fields)
        self.Resp = cyclone_srv_type(pkg, f"{ty}_Response", resp_fields)
        self.w = DataWriter(peer.dp, Topic(peer.dp, f"rq{node}/{service}Request", self.Req), reliable(10))
        self.r = DataReader(peer.dp, Topic(peer.dp, f"rr{node}/{service}Reply", self.Resp), reliable(10))
        self.seq = 0

    def call(self, timeout=10.0, resend=True, **kw):
        """Send the request (again each second until the server has matched, when `resend`; a request that changes
        state must go once: wait for the match instead) and return the reply with its sequence number."""
        self.seq += 1
        deadline = time.monotonic() + timeout
        if not resend:
            while not self.w.get_matched_subscriptions() or not self.r.get_matched_publications():
                assert time.monotonic() < deadline, "the service never matched"
                time.sleep(0.05)
            time.sleep(0.2)
        sent = 0.0
        while time.monotonic() < deadline:
            if sent == 0.0 or (resend and time.monotonic() - sent > 1.0):
                self.w.write(self.Req(client_id=CYCLONE_CLIENT, seq=self.seq, **kw))
                sent = time.monotonic()
            for s in valid(self.r.take(N=10)):
                if s.client_id == CYCLONE_CLIENT and s.seq == self.seq:
                    return s
            time.sleep(0.02)
        raise AssertionError(f"no reply to request {self.seq}")
