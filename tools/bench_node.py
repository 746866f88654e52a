"""Node benchmark against an independent Cyclone DDS peer: sensor-in → control-out and → candidates-out latency, CPU
and RSS over time.

Publishes a 1024×256 bgra8 image, a 30k-point cloud, speed and a target point at --rate Hz, and measures for every
candidate set: end-to-end latency (camera publish → candidates received, both on this machine's monotonic clock),
the node's own pipeline time (`inference_time_ms`: preprocessing + model + planning), and their difference, the
ROS-side overhead (DDS transport both ways, decoding, sync, queueing, message building). For every control that
carries a sent frame's stamp (one from a fresh plan; the gate's brakes carry the node's clock) it measures camera
publish → control received, and so the rate of control from fresh plans and the share of frames dropped. Reports the
node's and this harness's own CPU use (they share the machine's cores) and samples the node's RSS.

Must run in its own network namespace:
    unshare -n bash -c 'ip link set lo up && .venv/bin/python tools/bench_node.py --seconds 600'
"""
import argparse
import json
import os
import threading
import time
from pathlib import Path

import numpy as np
from cyclonedds.core import Listener

import ros_peer as rp
from machine import cpu_label

ap = argparse.ArgumentParser()
ap.add_argument("--rate", type=float, default=20.0)
ap.add_argument("--seconds", type=float, default=60.0)
ap.add_argument("--warmup", type=float, default=10.0, help="seconds excluded from the statistics and the RSS baseline")
ap.add_argument("--torch-threads", type=int, default=0, help="the node's torch_threads (0, its default: all cores)")
ap.add_argument("-p", "--param", action="append", default=[], metavar="NAME:=VALUE", help="another node parameter (repeatable)")
ap.add_argument("--weights", default=str(rp.ROOT / "weights" / "lite.safetensors"), help="the model the node runs (\"random\": untrained lite)")
ap.add_argument("--json", default=str(rp.ROOT / "results" / "bench_node.json"))
a = ap.parse_args()
assert rp.in_own_netns(), "run me inside my own network namespace (see the docstring)"

tmp = Path(os.environ.get("TMPDIR", "/tmp")) / f"endfuser_bench_{os.getpid()}"
tmp.mkdir(parents=True, exist_ok=True)
peer = rp.Peer(tmp)
peer.running = False  # this script reads candidates through a listener instead of the polling thread
P = peer.msg
model = ["-p", "init_random_preset:=lite"] if a.weights == "random" else ["-p", f"weights:={a.weights}"]
node, _log = rp.start_node("--params-file", str(rp.ROOT / "params" / "endfuser.yaml"), *model,
                           "-p", f"expected_rate_hz:={a.rate}", "-p", f"torch_threads:={a.torch_threads}",
                           *[x for p in a.param for x in ("-p", p)])

sent = {}  # camera stamp → publish monotonic time
rows = []
lock = threading.Lock()


class OnCandidates(Listener):
    def on_data_available(self, reader):
        now = time.monotonic()
        for s in rp.valid(reader.take(N=10)):
            key = rp.key(s.header.stamp)
            with lock:
                t_pub = sent.get(key)
                if t_pub is not None:
                    rows.append((t_pub, (now - t_pub) * 1e3, s.inference_time_ms, s.num_candidates))


controls = []  # (camera publish time, camera → control latency ms) for controls from a plan


class OnControl(Listener):
    def on_data_available(self, reader):
        now = time.monotonic()
        for s in rp.valid(reader.take(N=10)):
            with lock:
                t_pub = sent.get(rp.key(s.header.stamp))
                if t_pub is not None:
                    controls.append((t_pub, (now - t_pub) * 1e3))


last_diag = []


class OnDiag(Listener):
    def on_data_available(self, reader):
        for s in rp.valid(reader.take(N=10)):
            last_diag[:] = [s]


qos = rp.reliable(50)
diag_reader = peer.reader("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray", qos, listener=OnDiag())
reader = peer.reader("/endfuser/candidates", "endfuser_msgs/msg/TrajectoryCandidates", qos, listener=OnCandidates())
control_reader = peer.reader(*rp.OUTPUTS["control"], rp.reliable(10), listener=OnControl())

h, w, n = 256, 1024, 30000
rng = np.random.default_rng(0)
img = np.full((h, w, 4), 128, np.uint8).tobytes()
pts = np.concatenate([rng.uniform(-30, 30, (n, 2)), rng.uniform(-2.5, 0.5, (n, 1)), np.ones((n, 1))], 1).astype(np.float32).tobytes()
field = lambda nm, o: P("sensor_msgs/msg/PointField", name=nm, offset=o, datatype=7, count=1)  # noqa: E731
fields = [field("x", 0), field("y", 4), field("z", 8), field("intensity", 12)]

def cpu_seconds(pid):
    """User + system CPU seconds of a process, all its threads."""
    f = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


rss = []
cpu_at_warmup = None
t_start = time.monotonic()
period = 1.0 / a.rate
i = 0
while True:
    t_next = t_start + i * period
    now = time.monotonic()
    if now - t_start > a.seconds:
        break
    if t_next > now:
        time.sleep(t_next - now)
    if cpu_at_warmup is None and now - t_start >= a.warmup:
        cpu_at_warmup = (time.monotonic(), cpu_seconds(os.getpid()), cpu_seconds(node.pid))
    stamp = time.time_ns()
    hdr = lambda f: peer.header(stamp, f)  # noqa: E731
    cam = P("sensor_msgs/msg/Image", header=hdr("ego_vehicle/rgb_front"), height=h, width=w, encoding="bgra8", is_bigendian=0, step=4 * w, data=img)
    lid = P("sensor_msgs/msg/PointCloud2", header=hdr("ego_vehicle/lidar"), height=1, width=n, fields=fields, is_bigendian=False, point_step=16, row_step=16 * n, data=pts, is_dense=True)
    peer.writers["speed"].write(P("std_msgs/msg/Float32", data=4.0))
    peer.writers["target"].write(P("geometry_msgs/msg/PointStamped", header=hdr("base_link"), point=P("geometry_msgs/msg/Point", x=25.0, y=2.0, z=0.0)))
    peer.writers["lidar"].write(lid)
    # Serialise before starting the clock: the peer's own (Python) encoding time is not the node's latency.
    cam_bytes_ready = cam
    peer.writers["camera"].write(cam_bytes_ready)
    with lock:
        sent[(stamp // 10**9, stamp % 10**9)] = time.monotonic()
    if i % int(a.rate * 5) == 0:
        kb = int(next(l for l in open(f"/proc/{node.pid}/status") if l.startswith("VmRSS")).split()[1])
        rss.append((time.monotonic() - t_start, kb))
    i += 1
cpu_end = (time.monotonic(), cpu_seconds(os.getpid()), cpu_seconds(node.pid))
time.sleep(1.0)
inference = {kv.key: kv.value for st in last_diag[0].status if st.name.endswith(": inference") for kv in st.values}
rp.stop_node(node)

warm = t_start + a.warmup
r = np.array([x[1:] for x in rows if x[0] >= warm])
frames_in = sum(1 for k, t in sent.items() if t >= warm)
e2e, pipe = r[:, 0], r[:, 1]
over = e2e - pipe
base = next(kb for t, kb in rss if t >= a.warmup)
growth = (rss[-1][1] - base) / base * 100
pct = lambda v, q: float(np.percentile(v, q))  # noqa: E731
ctl = np.array([lat for t, lat in controls if t >= warm])
wall = cpu_end[0] - cpu_at_warmup[0]
cpu = {"harness_pct_of_one_core": 100 * (cpu_end[1] - cpu_at_warmup[1]) / wall, "node_pct_of_one_core": 100 * (cpu_end[2] - cpu_at_warmup[2]) / wall,
       "cores": os.cpu_count(), "model": cpu_label()}
out = {
    "rate_hz": a.rate, "seconds": a.seconds, "warmup_s": a.warmup, "torch_threads": a.torch_threads, "params": a.param,
    "frames_in": frames_in, "candidate_sets_out": int(len(r)), "output_rate_hz": len(r) / (a.seconds - a.warmup),
    "num_candidates": int(r[0, 2]),
    "weights": a.weights,
    "controls_from_plans": int(len(ctl)), "control_rate_hz": len(ctl) / (a.seconds - a.warmup),
    "frames_dropped_pct": 100 * (1 - len(ctl) / max(frames_in, 1)),
    "control_ms": {"p50": pct(ctl, 50), "p95": pct(ctl, 95), "p99": pct(ctl, 99)},
    "cpu": cpu,
    "e2e_ms": {"p50": pct(e2e, 50), "p95": pct(e2e, 95)},
    "pipeline_ms": {"p50": pct(pipe, 50), "p95": pct(pipe, 95)},
    "overhead_ms": {"p50": pct(over, 50), "p95": pct(over, 95)},
    "node_internal_last_200_frames_ms": {k: inference[k] for k in inference if k.endswith(("_p50", "_p95"))},
    "rss_kb": rss, "rss_growth_pct_after_warmup": growth,
}
print(f"{a.rate:.0f} Hz input for {a.seconds:.0f} s ({a.warmup:.0f} s warm-up excluded): {frames_in} frames in, "
      f"{len(r)} candidate sets (N={out['num_candidates']}) out = {out['output_rate_hz']:.1f} Hz")
print(f"control from fresh plans: {len(ctl)} = {out['control_rate_hz']:.2f} Hz, {out['frames_dropped_pct']:.2f} % of frames dropped; "
      f"camera → control ms p50 {out['control_ms']['p50']:.1f}, p95 {out['control_ms']['p95']:.1f}, p99 {out['control_ms']['p99']:.1f}")
print(f"CPU {cpu['model']}, {cpu['cores']} cores: node {cpu['node_pct_of_one_core']:.0f} % of one core, this harness {cpu['harness_pct_of_one_core']:.0f} %")
print(f"{'ms':>22} {'p50':>8} {'p95':>8}")
for k in ["e2e_ms", "pipeline_ms", "overhead_ms"]:
    print(f"{k:>22} {out[k]['p50']:8.2f} {out[k]['p95']:8.2f}")
print("node-internal, last 200 frames (sensor message received → candidates published):")
for k in ["sensor_to_output_ms", "overhead_ms", "queue_wait_ms"]:
    print(f"{k:>22} {inference[k + '_p50']:>8} {inference[k + '_p95']:>8}")
print(f"RSS {base / 1024:.1f} MiB after warm-up → {rss[-1][1] / 1024:.1f} MiB at the end ({growth:+.2f} %)")
Path(a.json).parent.mkdir(parents=True, exist_ok=True)
Path(a.json).write_text(json.dumps(out, indent=1))
