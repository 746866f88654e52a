"""Soak with faults (a benchmark, not a test): the node with the shipped `lite` weights (N=128, 2 DDIM steps) fed at
20 Hz by an independent Cyclone DDS peer (bgra8 1024x256 camera, 30k-point cloud, speed, target point) while faults
arrive on a schedule:
- every 10 s a burst of malformed messages (one per class of a rotating set);
- every 2 min a LiDAR dropout (2 s) and, a minute later, a planner stall (1.5 s, injected through the TEST ONLY
  topic);
- every minute a parameter abuse (a refused set through the parameter service).

Reports the RSS slope (MB/h) and growth after warm-up, the worst brake latency per fault kind, the candidate and
planned-control rates, and the crash count; writes JSON and a PNG of RSS and control over time.

Must run in its own network namespace (tools/soak.sh does):
    unshare -n bash -c 'ip link set lo up && .venv/bin/python tools/soak_node.py --minutes 30'
"""
import argparse
import json
import os
import threading
import time
from pathlib import Path

import numpy as np

import ros_peer as rp
from machine import cpu_label

ap = argparse.ArgumentParser()
ap.add_argument("--minutes", type=float, default=30.0)
ap.add_argument("--warmup", type=float, default=60.0, help="seconds excluded from the RSS baseline and the rates")
ap.add_argument("--json", default=str(rp.ROOT / "results" / "soak_30min.json"))
ap.add_argument("-p", "--param", action="append", default=[], metavar="NAME:=VALUE", help="another node parameter (repeatable), e.g. recorder.enabled:=true")
ap.add_argument("--png", default=str(rp.ROOT / "results" / "soak_30min.png"))
a = ap.parse_args()
assert rp.in_own_netns(), "run me inside my own network namespace (see the docstring)"

PLAN_TIMEOUT, INPUT_TIMEOUT, PERIOD = 0.3, 0.5, 0.05
tmp = Path(os.environ.get("TMPDIR", "/tmp")) / f"endfuser_soak_{os.getpid()}"
tmp.mkdir(parents=True, exist_ok=True)
peer = rp.Peer(tmp)
# The peer keeps only what the soak reads, as small tuples: storing 30 minutes of candidate and marker objects
# (millions of Python objects) made the garbage collector stall the sensor thread for seconds.
peer.running = False
peer.thread.join()
got = {"control": [], "candidates": [], "diagnostics": []}


def poll():
    readers = {k: peer.readers[k] for k in got}
    while peer_alive[0]:
        for k, r in readers.items():
            for smp in rp.valid(r.take(N=100)):
                t = time.monotonic()
                if k == "control":
                    got[k].append((t, rp.key(smp.header.stamp), rp.is_brake(smp)))
                elif k == "candidates":
                    got[k].append(t)
                else:
                    got[k][:] = [smp]
        time.sleep(0.005)


peer_alive = [True]
threading.Thread(target=poll, daemon=True).start()
peer.add_fault_writer()
node, log = rp.start_node("--params-file", str(rp.ROOT / "params" / "endfuser.yaml"), "-p", "test_only.fault_injection:=true",
                          "-p", f"plan_timeout_s:={PLAN_TIMEOUT}", *[x for p in a.param for x in ("-p", p)])
rp.wait_for(lambda: got["diagnostics"] or node.poll() is not None, 60, "the node's first diagnostics")
assert node.poll() is None, "".join(log)
cpu = cpu_label()
print(f"CPU: {cpu}; {os.cpu_count()} cores; {a.minutes:.0f} min at 20 Hz")

P = peer.msg
now_hdr = lambda f: peer.header(time.time_ns(), f)  # noqa: E731
fld = lambda n, o, dt=7: P("sensor_msgs/msg/PointField", name=n, offset=o, datatype=dt, count=1)  # noqa: E731
xyz = [fld("x", 0), fld("y", 4), fld("z", 8)]
MALFORMED = [
    ("camera", lambda: P("sensor_msgs/msg/Image", header=now_hdr("cam"), height=256, width=1024, encoding="bgra8", is_bigendian=0, step=100, data=bytes(100))),
    ("camera", lambda: P("sensor_msgs/msg/Image", header=now_hdr("cam"), height=4, width=8, encoding="yuv422", is_bigendian=0, step=32, data=bytes(128))),
    ("lidar", lambda: P("sensor_msgs/msg/PointCloud2", header=now_hdr("lidar"), height=1, width=100, fields=xyz[:2], is_bigendian=False, point_step=12, row_step=1200, data=bytes(1200), is_dense=True)),
    ("lidar", lambda: P("sensor_msgs/msg/PointCloud2", header=now_hdr("lidar"), height=1, width=10**7, fields=xyz, is_bigendian=False, point_step=12, row_step=12 * 10**7, data=b"", is_dense=True)),
    ("speed", lambda: P("std_msgs/msg/Float32", data=float("nan"))),
    ("target", lambda: P("geometry_msgs/msg/PointStamped", header=now_hdr("camera_link"), point=P("geometry_msgs/msg/Point", x=1.0, y=0.0, z=0.0))),
]
ABUSE = [("num_candidates", 2000000000), ("num_candidates", 300000), ("eta", ".nan"), ("weights", "/tmp/x"), ("safety_lambda", "50.0"), ("selection", "best")]

import resource  # noqa: E402
cpu0 = resource.getrusage(resource.RUSAGE_SELF)
events = []  # (kind, monotonic time, detail)
rss = []
t0 = time.monotonic()
end = t0 + a.minutes * 60
with rp.Stream(peer, hz=20.0) as s:
    next_burst, next_abuse, next_drop, next_stall = t0 + 10, t0 + 45, t0 + 90, t0 + 150
    i_burst = i_abuse = 0
    while time.monotonic() < end:
        now = time.monotonic()
        if node.poll() is not None:
            events.append(("crash", now, node.returncode))
            break
        if len(rss) == 0 or now - rss[-1][0] >= 5.0:
            kb = int(next(l for l in open(f"/proc/{node.pid}/status") if l.startswith("VmRSS")).split()[1])
            rss.append((now, kb))
        if now >= next_burst:
            for k in range(len(MALFORMED)):
                topic, make = MALFORMED[(i_burst + k) % len(MALFORMED)]
                peer.writers[topic].write(make())
            events.append(("malformed_burst", now, len(MALFORMED)))
            i_burst += 1
            next_burst += 10
        if now >= next_abuse:
            name, value = ABUSE[i_abuse % len(ABUSE)]
            ok, r = rp.ros2_param("set", name, value)
            events.append(("parameter_abuse", now, {"name": name, "value": str(value), "refused": not ok}))
            i_abuse += 1
            next_abuse += 60
        if now >= next_drop:
            s.skip.add("lidar")
            last_lidar = s.last_sent.get("lidar", now)
            events.append(("lidar_dropout", now, {"last_lidar_sent": last_lidar}))
            time.sleep(2.0)
            s.skip.discard("lidar")
            next_drop += 120
        if now >= next_stall:
            rp.inject(peer, "stall 1.5")
            events.append(("planner_stall", now, {}))
            next_stall += 120
        time.sleep(0.02)
    time.sleep(1.5)
alive = node.poll() is None
cpu1 = resource.getrusage(resource.RUSAGE_SELF)
harness_cpu = (cpu1.ru_utime + cpu1.ru_stime - cpu0.ru_utime - cpu0.ru_stime) / (time.monotonic() - t0)
diag = {kv.key: kv.value for st in got["diagnostics"][-1].status for kv in st.values} if got["diagnostics"] else {}
recorder = {kv.key: kv.value for st in got["diagnostics"][-1].status if st.name.endswith(": recorder") for kv in st.values} if got["diagnostics"] else {}
rp.stop_node(node)
peer_alive[0] = False

stamps = {k for _, k in s.sent}
gate_brakes = np.array([t for t, k, brake in got["control"] if brake and k not in stamps])
planned_t = np.array([t for t, k, _ in got["control"] if k in stamps])
# Gaps in what the harness itself sent (it shares the two cores): a brake after such a gap is the node doing its job.
send_t = np.array([t for t, _ in s.sent])


def first_brake_after(t):
    later = gate_brakes[gate_brakes >= t]
    return float(later[0]) if len(later) else None


lat = {"planner_stall": [], "lidar_dropout": []}
for kind, t, d in events:
    if kind == "planner_stall":
        # From the last control planned before the stall: its data was fresh then, so the deadline counts from it.
        prev = planned_t[planned_t <= t]
        fb = first_brake_after(t)
        if fb is not None and len(prev):
            lat[kind].append({"from_injection_s": fb - t, "from_last_plan_s": fb - float(prev[-1])})
    if kind == "lidar_dropout":
        fb = first_brake_after(t)
        if fb is not None:
            lat[kind].append({"from_last_lidar_s": fb - d["last_lidar_sent"]})
# Brakes outside any fault window: a plan deadline too tight for this machine would show here.
windows = [(t, t + {"planner_stall": 1.5, "lidar_dropout": 2.0}.get(k, 0.0) + 1.0) for k, t, _ in events if k in ("planner_stall", "lidar_dropout")]
outside = [b for b in gate_brakes if b >= t0 + a.warmup and not any(lo <= b <= hi for lo, hi in windows)]


def sensor_gap_before(b):
    prev = send_t[send_t <= b]
    return b - prev[-1] if len(prev) else float("inf")


harness_gap = [b for b in outside if sensor_gap_before(b) > 0.2]
spurious = [b for b in outside if sensor_gap_before(b) <= 0.2]
warm = t0 + a.warmup
r = np.array([(t - t0, kb / 1024) for t, kb in rss])
rw = r[r[:, 0] >= a.warmup]
slope_mb_h = float(np.polyfit(rw[:, 0] / 3600, rw[:, 1], 1)[0]) if len(rw) > 2 else float("nan")
growth = float((rw[-1, 1] - rw[0, 1]) / rw[0, 1] * 100) if len(rw) else float("nan")
dur = time.monotonic() - warm
cands = [t for t in got["candidates"] if t >= warm]
gaps = np.diff(send_t[send_t >= warm])
out = {
    "cpu": cpu, "minutes": a.minutes, "warmup_s": a.warmup, "plan_timeout_s": PLAN_TIMEOUT, "input_timeout_s": INPUT_TIMEOUT,
    "crashes": 0 if alive else 1, "node_alive_at_end": alive,
    "rss_mib_after_warmup": float(rw[0, 1]), "rss_mib_end": float(rw[-1, 1]), "rss_growth_pct": growth, "rss_slope_mb_per_h": slope_mb_h,
    "candidate_rate_hz": len(cands) / dur, "planned_control_rate_hz": float(np.sum(planned_t >= warm)) / dur,
    "faults": {k: sum(1 for e in events if e[0] == k) for k in ["malformed_burst", "parameter_abuse", "lidar_dropout", "planner_stall"]},
    "abuse_refused": all(e[2]["refused"] for e in events if e[0] == "parameter_abuse"),
    "worst_brake_s": {
        "planner_stall_from_last_plan": max((x["from_last_plan_s"] for x in lat["planner_stall"]), default=None),
        "planner_stall_from_injection": max((x["from_injection_s"] for x in lat["planner_stall"]), default=None),
        "lidar_dropout_from_last_lidar": max((x["from_last_lidar_s"] for x in lat["lidar_dropout"]), default=None),
    },
    "brakes_outside_fault_windows": len(outside),
    "brakes_outside_fault_windows_after_a_harness_send_gap": len(harness_gap),
    "brakes_outside_fault_windows_with_inputs_flowing": len(spurious),
    "harness_cpu_cores": harness_cpu,
    "harness_send_gap_s": {"p50": float(np.median(gaps)), "p99": float(np.percentile(gaps, 99)), "max": float(gaps.max())},
    "brake_times_outside_fault_windows_s": [float(b - t0) for b in outside],
    "brake_goal_s": {"planner_stall": PLAN_TIMEOUT + PERIOD, "lidar_dropout": INPUT_TIMEOUT + PERIOD},
    "params": a.param, "recorder": recorder,
    "node_counters": {k: v for k, v in diag.items() if k.startswith(("malformed_", "brake_ticks_", "frames_", "parameter_sets", "inference_panics", "output_drops"))},
    "rss_mib": r.tolist(), "events": [(k, t - t0, d if not isinstance(d, dict) else {kk: (vv - t0 if kk == "last_lidar_sent" else vv) for kk, vv in d.items()}) for k, t, d in events],
}
print(f"| measure | value | goal |\n|---|---:|---|")
print(f"| crashes | {out['crashes']} | 0 |")
print(f"| RSS after warm-up → end | {out['rss_mib_after_warmup']:.1f} → {out['rss_mib_end']:.1f} MiB ({growth:+.2f} %) | < 5 % |")
print(f"| RSS slope | {slope_mb_h:+.2f} MB/h | |")
print(f"| candidate rate | {out['candidate_rate_hz']:.2f} Hz | |")
print(f"| planned control rate | {out['planned_control_rate_hz']:.2f} Hz | |")
w = out["worst_brake_s"]
fmt = lambda v: "n/a" if v is None else f"{v * 1e3:.0f} ms"  # noqa: E731
print(f"| worst brake, planner stall (from the last fresh plan) | {fmt(w['planner_stall_from_last_plan'])} | ≤ {1e3 * (PLAN_TIMEOUT + PERIOD):.0f} ms |")
print(f"| worst brake, planner stall (from the injection) | {fmt(w['planner_stall_from_injection'])} | |")
print(f"| worst brake, LiDAR dropout (from the last LiDAR sent) | {fmt(w['lidar_dropout_from_last_lidar'])} | ≤ {1e3 * (INPUT_TIMEOUT + PERIOD):.0f} ms |")
print(f"| fail-safe brakes outside fault windows: after a > 0.2 s gap in the harness's own sending | {len(harness_gap)} | |")
print(f"| fail-safe brakes outside fault windows, inputs flowing | {len(spurious)} | 0 |")
print(f"| harness CPU use (the peer shares the two cores) | {harness_cpu:.2f} cores | |")
print(f"| harness send interval p50 / p99 / max | {1e3 * np.median(gaps):.0f} / {1e3 * np.percentile(gaps, 99):.0f} / {1e3 * gaps.max():.0f} ms | 50 ms |")
print(f"| faults | {out['faults']} | |")
if recorder:
    print(f"| recorder: segments written / dropped, MB written, messages dropped | {recorder['segments_written']} / {recorder['dropped_segments']}, "
          f"{recorder['bytes_written_mb']} MB, {recorder['dropped_messages']} | |")
Path(a.json).parent.mkdir(parents=True, exist_ok=True)
Path(a.json).write_text(json.dumps(out, indent=1))
try:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    ax1.plot(r[:, 0] / 60, r[:, 1])
    ax1.set_ylim(bottom=0)
    ax1.set_ylabel("node RSS (MiB)")
    ax1.set_title(f"soak with faults, {a.minutes:.0f} min at 20 Hz ({cpu})")
    ax2.hist((planned_t - t0) / 60, bins=int(a.minutes * 6), alpha=0.7, label="planned controls per 10 s")
    ax2.hist((gate_brakes - t0) / 60, bins=int(a.minutes * 6), alpha=0.7, label="fail-safe brakes per 10 s")
    for k, t, _ in events:
        if k in ("planner_stall", "lidar_dropout"):
            ax2.axvline((t - t0) / 60, color="red" if k == "planner_stall" else "purple", lw=0.5)
    ax2.set_xlabel("minutes")
    ax2.legend(loc="upper right")
    fig.tight_layout()
    fig.savefig(a.png, dpi=100)
except ImportError:
    pass
