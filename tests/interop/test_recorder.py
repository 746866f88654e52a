"""The hard-case recorder (`recorder.*`), against independent peers in the node's own network namespace: segments
cut by `~/snapshot` (rclpy on rmw_fastrtps_cpp and rmw_cyclonedds's request format) and by σ²_s, read back with
the mcap and rosbags readers; a segment replayed into a fresh node with launch_scripts/replay_bag.py gives the
same candidates; a stalled writer never delays a brake; a SIGKILL mid-write leaves every completed segment readable
and the partial one is removed at the next start."""
import json
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from cyclonedds.idl import types as t
from mcap.reader import make_reader
from rosbags.highlevel import AnyReader

import ros_peer as rp
from ros_peer import Stream, controls, inject, is_brake, latest_diag, planned
from test_rclpy import in_ros_env

pytestmark = pytest.mark.skipif(not rp.in_own_netns(), reason="DDS tests run only inside their own network namespace")

PRE, POST = 2.0, 1.0
INPUTS = {"/carla/ego_vehicle/rgb_front/image", "/carla/ego_vehicle/lidar", "/carla/ego_vehicle/speedometer", "/endfuser/target_point"}
OUTPUTS = {"/endfuser/candidates", "/carla/ego_vehicle/vehicle_control_cmd", "/endfuser/cmd_vel", "/endfuser/speed_variance", "/diagnostics"}


LITE = rp.ROOT / "weights" / "lite.safetensors"


def start(peer, directory, *args, weights=None):
    model = ("-p", f"weights:={weights}") if weights else ("-p", "init_random_preset:=lite")
    return rp.start_node_ready(peer, *model, "-p", "safety_rule:=false", "-p", "torch_threads:=1", "-p", "expected_rate_hz:=10.0",
                               "-p", "recorder.enabled:=true", "-p", f"recorder.directory:={directory}", "-p", f"recorder.pre_seconds:={PRE}",
                               "-p", f"recorder.post_seconds:={POST}", *args)


def segments(directory):
    return sorted(p for p in Path(directory).iterdir() if p.is_dir() and (p / "metadata.yaml").exists())


def read_segment(seg):
    """Messages (topic, log time ns) and the MCAP metadata records, with Foxglove's mcap reader."""
    with open(seg / f"{seg.name}.mcap", "rb") as f:
        r = make_reader(f)
        msgs = [(ch.topic, m.log_time) for _, ch, m in r.iter_messages()]
        meta = {m.name: dict(m.metadata) for m in r.iter_metadata()}
        schemas = {ch.topic: s.name for s, ch, _ in r.iter_messages()}
    return msgs, meta, schemas


def snapshot_rclpy():
    """Call ~/snapshot from rclpy (rmw_fastrtps_cpp, the default stack); returns (success, message)."""
    probe = Path(__file__).with_name("rclpy_snapshot.py")
    r = subprocess.run(in_ros_env(f'exec python "{probe}"'), capture_output=True, text=True, timeout=90)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_a_snapshot_holds_the_inputs_and_outputs_around_it_and_replays_to_the_same_candidates(tmp_path):
    peer, rec = rp.Peer(tmp_path), tmp_path / "rec"
    node, log = start(peer, rec, "-p", "recorder.sigma_threshold:=1000.0", weights=LITE)
    try:
        with Stream(peer) as st:
            time.sleep(PRE + 2.0)
            t_call = time.time_ns()
            ok, path = snapshot_rclpy()
            t_reply = time.time_ns()
            time.sleep(0.5)
            # rmw_cyclonedds's request format too: a second segment.
            snap = rp.CycloneClient(peer, "snapshot", {}, {"success": t.uint8, "message": str}, pkg="std_srvs", ty="Trigger")
            second = snap.call(timeout=30.0, resend=False, structure_needs_at_least_one_member=0)
        diag = rp.next_diag(peer, ": recorder", time.monotonic())
    finally:
        rp.stop_node(node)
        peer.running = False
    assert ok, path
    seg = Path(path)
    # Named by time and causes (a fail-safe brake for a momentarily stale plan on two busy cores may join in).
    assert seg.parent == rec and "service" in seg.name.split("_", 1)[1].split("+") and (seg / "metadata.yaml").exists(), path
    assert second.success and Path(second.message) != seg and Path(second.message).exists(), second
    assert int(diag[1]["segments_written"]) >= 2, diag
    msgs, meta, schemas = read_segment(seg)
    topics = {tp for tp, _ in msgs}
    assert INPUTS | OUTPUTS <= topics, f"missing: {(INPUTS | OUTPUTS) - topics}"
    assert schemas["/endfuser/candidates"] == "endfuser_msgs/msg/TrajectoryCandidates"
    # The window, by the original receive times: from PRE before the first trigger to POST after the last, the
    # snapshot, which the node took between the call and its reply. Every topic sends at 10 Hz or more.
    m = meta["endfuser_recorder"]
    first, last = min(t for _, t in msgs), max(t for _, t in msgs)
    t_first, t_last = int(m["first_trigger_ns"]), int(m["last_trigger_ns"])
    assert t_call <= t_last <= t_reply, ((t_last - t_call) / 1e9, (t_reply - t_call) / 1e9)
    assert 0 <= first - (t_first - PRE * 1e9) <= 0.15e9, (first - t_first) / 1e9
    assert 0 <= (t_last + POST * 1e9) - last <= 0.15e9, (last - t_last) / 1e9
    cams = sorted(t for tp, t in msgs if tp == "/carla/ego_vehicle/rgb_front/image")
    assert len(cams) >= 0.8 * 10 * (PRE + POST), len(cams)
    assert "service" in m["causes"].split(",") and float(m["pre_seconds"]) == PRE and float(m["post_seconds"]) == POST, m
    assert float(m["peak_speed_variance"]) >= 0.0 and m["node"] == "/endfuser"
    assert meta["endfuser_parameters"]["recorder.enabled"] == "true" and meta["endfuser_parameters"]["seed"] == "0"
    # rosbags reads it as a rosbag2 (metadata.yaml, RIHS01 hashes, message definitions) and decodes every message.
    with AnyReader([seg], default_typestore=peer.ts) as r:
        assert all(c.digest.startswith("RIHS01_") for c in r.connections), [c.digest for c in r.connections]
        n = sum(1 for c, _, raw in r.messages() if r.deserialize(raw, c.msgtype) is not None)
        recorded = [r.deserialize(raw, c.msgtype) for c, _, raw in r.messages(connections=[c for c in r.connections if c.topic == "/endfuser/candidates"])]
    assert n == len(msgs)

    # `endfuser recordings` lists it, and exports its frames to the TF++ layout: the camera as JPEG, the sweep in the
    # CARLA ego frame (lidar.extrinsics: 2.5 m up, so the stream's z = -2.5 m points are at 0; y flips), the speed
    # and target point in TF++'s convention.
    listing = subprocess.run([str(rp.ENDFUSER), "recordings", str(rec)], capture_output=True, text=True, timeout=60, check=True).stdout
    assert seg.name in listing and "service" in listing, listing
    route = tmp_path / "exported"
    subprocess.run([str(rp.ENDFUSER), "recordings", str(rec), "--export", seg.name, "--out", str(route)], capture_output=True, text=True, timeout=120, check=True)
    import gzip
    import laspy
    from PIL import Image as PILImage
    frames = sorted((route / "rgb").glob("*.jpg"))
    assert len(frames) >= len(cams) - 2, (len(frames), len(cams))
    assert PILImage.open(frames[0]).size == (1024, 256)
    las = laspy.read(sorted((route / "lidar").glob("*.laz"))[0])
    xyz = np.stack([las.x, las.y, las.z], 1)
    sent = np.frombuffer(st.pts, np.float32).reshape(-1, 4)[:, :3].astype(np.float64)
    assert len(xyz) == len(sent)
    np.testing.assert_allclose(xyz, sent * [1.0, -1.0, 1.0] + [0.0, 0.0, 2.5], atol=2e-3)
    meas = json.loads(gzip.open(sorted((route / "measurements").glob("*.json.gz"))[0]).read())
    assert meas["speed"] == 4.0 and meas["target_point"] == [25.0, -2.0], meas
    assert len(meas["endfuser"]["selected_waypoints"]) == 8

    # Replayed into a fresh node (same weights, same seed) by the project's replay harness: the same frames give the
    # same candidates.
    (tmp_path / "replay").mkdir()
    peer2, out = rp.Peer(tmp_path / "replay"), tmp_path / "outputs"
    node2, log2 = rp.start_node_ready(peer2, "-p", f"weights:={LITE}", "-p", "torch_threads:=1", "-p", "expected_rate_hz:=10.0")
    try:
        r = subprocess.run(in_ros_env(f'exec python "{rp.ROOT / "launch_scripts" / "replay_bag.py"}" "{seg}" --record "{out}"'), capture_output=True, text=True, timeout=180)
    finally:
        rp.stop_node(node2)
        peer2.running = False
    assert r.returncode == 0, f"{r.stdout}\n{r.stderr}\n{''.join(log2[-20:])}"
    with AnyReader([out], default_typestore=peer.ts) as rd:
        replayed = {(c.header.stamp.sec, c.header.stamp.nanosec): c for c in
                    (rd.deserialize(raw, co.msgtype) for co, _, raw in rd.messages(connections=[x for x in rd.connections if x.topic == "/endfuser/candidates"]))}
    both = [(c, replayed[(c.header.stamp.sec, c.header.stamp.nanosec)]) for c in recorded if (c.header.stamp.sec, c.header.stamp.nanosec) in replayed]
    assert len(both) >= 0.7 * len(recorded), f"{len(both)} of {len(recorded)} recorded frames were planned again:\n{r.stdout}"
    for a, b in both:
        np.testing.assert_allclose(np.asarray(b.waypoints), np.asarray(a.waypoints), atol=1e-4)
        np.testing.assert_allclose(np.asarray(b.speeds), np.asarray(a.speeds), atol=1e-4)
    print(f"segment {seg.name}: {len(msgs)} messages, {len(cams)} frames; {len(both)} of {len(recorded)} candidate sets reproduced")


def test_high_sigma_cuts_segments_and_a_stalled_writer_never_delays_a_brake(tmp_path):
    """σ²_s above a threshold of 0 triggers on every plan: one long segment, cut at the buffer bound. The writer is
    stalled mid-segment; the camera then stops, and the brake still comes within the input deadline."""
    peer, rec = rp.Peer(tmp_path), tmp_path / "rec"
    peer.add_fault_writer()
    node, log = start(peer, rec, "-p", "recorder.sigma_threshold:=0.0", "-p", "recorder.max_buffer_mb:=40", "-p", "test_only.fault_injection:=true",
                      "-p", "input_timeout_s:=0.5")
    try:
        with Stream(peer) as s:
            time.sleep(2.0)
            inject(peer, "recorder_stall 8")
            rp.wait_for(lambda: segments(rec) or any("writer stalls" in line for line in log), 30.0, "the writer stalls")
            time.sleep(1.0)
            s.skip = {"camera", "lidar"}  # camera and LiDAR stop; speed and target go on
            time.sleep(0.2)
            t_stop = s.last_sent["camera"]
            time.sleep(2.0)
            s.skip = set()
            time.sleep(8.0)
        assert node.poll() is None
        after = controls(peer, t_stop)
        brakes = [t for t, c in after if is_brake(c) and (t, c) not in planned(s, after)]
        diag = rp.next_diag(peer, ": recorder", time.monotonic())
    finally:
        rp.stop_node(node)
        peer.running = False
    assert any("writer stalls" in line for line in log), "".join(log[-20:])
    assert brakes, "no brake after the camera stopped"
    # The last frame's inputs go stale input_timeout_s after it; the control loop sees that within a period (and
    # 0.25 s of slack for scheduling on two cores).
    assert brakes[0] - t_stop <= 0.5 + 0.05 + 0.25, f"first brake {brakes[0] - t_stop:.3f} s after the last camera frame"
    segs = segments(rec)
    assert segs, "no segment written"
    for seg in segs:
        msgs, meta, _ = read_segment(seg)
        assert "sigma" in meta["endfuser_recorder"]["causes"].split(","), meta
        assert float(meta["endfuser_recorder"]["peak_speed_variance"]) > 0.0
    print(f"first brake {1e3 * (brakes[0] - t_stop):.0f} ms after the camera stopped, with the writer stalled; "
          f"{len(segs)} segments; recorder diagnostics {diag[0].message}: {diag[1]}")


def test_sigkill_mid_write_leaves_completed_segments_readable_and_the_partial_one_is_removed(tmp_path):
    peer, rec = rp.Peer(tmp_path), tmp_path / "rec"
    peer.add_fault_writer()
    node, log = start(peer, rec, "-p", "recorder.sigma_threshold:=1000.0", "-p", "test_only.fault_injection:=true")
    snap = rp.CycloneClient(peer, "snapshot", {}, {"success": t.uint8, "message": str}, pkg="std_srvs", ty="Trigger")
    try:
        with Stream(peer):
            time.sleep(PRE + 0.5)
            done = snap.call(timeout=30.0, resend=False, structure_needs_at_least_one_member=0)
            assert done.success, done.message
            inject(peer, "recorder_stall 30")
            time.sleep(0.3)
            snap.seq += 1
            snap.w.write(snap.Req(client_id=rp.CYCLONE_CLIENT, seq=snap.seq, structure_needs_at_least_one_member=0))
            rp.wait_for(lambda: any("writer stalls" in line for line in log), 20.0, "the writer stalls mid-segment")
            partial = [p for p in rec.iterdir() if p.name.endswith(".partial")]
            assert partial, list(rec.iterdir())
            node.send_signal(signal.SIGKILL)
            node.wait(timeout=10)
    finally:
        if node.poll() is None:
            node.kill()
    with AnyReader([Path(done.message)], default_typestore=peer.ts) as r:
        assert sum(1 for c, _, raw in r.messages() if r.deserialize(raw, c.msgtype) is not None) > 0
    node2, log2 = start(peer, rec, "-p", "recorder.sigma_threshold:=1000.0")
    try:
        diag = rp.next_diag(peer, ": recorder", time.monotonic(), timeout=10.0)
    finally:
        rp.stop_node(node2)
        peer.running = False
    assert not [p for p in rec.iterdir() if p.name.endswith(".partial")], list(rec.iterdir())
    assert diag[1]["partial_segments_removed"] == "1", diag[1]
    assert any("removed" in line and ".partial" in line for line in log2), "".join(log2[-20:])
    assert segments(rec) == [Path(done.message)]
