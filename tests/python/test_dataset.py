"""The synthetic dataset in the TF++ layout, read back with independent readers (laspy + lazrs, gzip/json, PIL)."""
import gzip
import json
import subprocess
from pathlib import Path

import laspy
import numpy as np
from PIL import Image

ROOT = Path(__file__).resolve().parents[2]
BIN = ROOT / "target" / "release" / "endfuser"
TFPP_MEASUREMENT_FIELDS = {
    "pos_global", "theta", "speed", "ego_matrix", "target_point", "target_point_next", "aim_wp", "route", "command",
    "next_command", "target_speed", "steer", "throttle", "brake", "control_brake", "angle", "junction",
    "vehicle_hazard", "light_hazard", "walker_hazard", "stop_sign_hazard", "stop_sign_close", "walker_close",
    "augmentation_translation", "augmentation_rotation",
}


def load(p):
    return json.load(gzip.open(p))


def test_tfpp_layout_roundtrip(tmp_path):
    subprocess.run([str(BIN), "sim", "collect", "--out", str(tmp_path), "--routes", "1", "--towns", "1", "--seconds", "12", "--jobs", "1", "--bag"],
                   check=True, capture_output=True)
    routes = list((tmp_path / "synth").glob("Routes_*_Repetition0/*"))
    assert len(routes) == 1
    r = routes[0]
    n = len(list((r / "rgb").glob("*.jpg")))
    assert n == 48, "12 s at 4 Hz"
    for sub, ext in [("lidar", "laz"), ("measurements", "json.gz"), ("boxes", "json.gz")]:
        assert sorted(p.name for p in (r / sub).iterdir()) == [f"{i:04d}.{ext}" for i in range(n)]
    res = load(r / "results.json.gz")
    assert set(res["scores"]) >= {"score_composed", "score_route", "score_penalty"}

    img = Image.open(r / "rgb" / "0010.jpg")
    assert img.size == (1024, 256) and img.mode == "RGB"

    ms = [load(r / "measurements" / f"{i:04d}.json.gz") for i in range(n)]
    assert set(ms[0]) == TFPP_MEASUREMENT_FIELDS
    # TF++'s waypoint labels: wp_k = R0ᵀ (t_k − t0) from the ego_matrix of the 8 following frames (0.25 s apart).
    # Their Algorithm-1 speed must match the speedometer over the same interval.
    errs = []
    for i in range(10, n - 9):
        m0 = np.array(ms[i]["ego_matrix"])
        wps = [np.linalg.inv(m0) @ np.array(ms[i + k]["ego_matrix"]) @ np.array([0, 0, 0, 1.0]) for k in range(1, 9)]
        wps = np.array(wps)[:, :2]
        label_speed = np.linalg.norm(wps[1] - wps[3]) * 2
        meas_speed = np.mean([ms[i + k]["speed"] for k in (2, 3, 4)])
        errs.append(abs(label_speed - meas_speed))
        assert wps[7][0] >= -0.01, "the future trajectory lies ahead"
    assert np.median(errs) < 0.3, f"label speed vs speedometer: median error {np.median(errs):.3f} m/s"

    for i in (0, n // 2, n - 1):
        las = laspy.read(r / "lidar" / f"{i:04d}.laz")
        assert las.header.point_format.id == 0
        assert np.allclose(las.header.scales, 0.001)
        xyz = np.stack([las.x, las.y, las.z], 1)
        assert np.allclose(las.header.offsets, xyz.min(0), atol=0.002), "offsets are the per-axis minimum"
        # One half sweep per 20 Hz tick (~30k points); saved frames after the first merge the previous half too.
        assert (40000 < len(xyz) < 70000) if i > 0 else (20000 < len(xyz) < 35000), len(xyz)
        assert np.isfinite(xyz).all() and xyz[:, 2].min() > -0.05
        assert (np.abs(xyz[:, 2]) < 0.05).mean() > 0.3, "plenty of ground returns at z = 0 (ego frame)"
        assert np.linalg.norm(xyz[:, :2], axis=1).max() < 86.0
        bx = load(r / "boxes" / f"{i:04d}.json.gz")
        assert bx[0]["class"] == "ego_car"
        for b in bx[1:]:
            assert b["class"] in {"car", "walker", "traffic_light"} and b["distance"] < 40.0
            assert abs(np.hypot(*b["position"][:2]) - b["distance"]) < 1e-6


def test_rosbag2_export_reads_with_rosbags(tmp_path):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    subprocess.run([str(BIN), "sim", "collect", "--out", str(tmp_path), "--routes", "1", "--towns", "1", "--seconds", "4", "--jobs", "1", "--bag"],
                   check=True, capture_output=True)
    bag = next((tmp_path / "synth").glob("Routes_*/*/bag"))
    counts = {}
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as r:
        for conn, t, raw in r.messages():
            m = r.deserialize(raw, conn.msgtype)
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
            if conn.topic == "/carla/ego_vehicle/rgb_front/image":
                assert m.encoding == "bgra8" and len(m.data) == 1024 * 256 * 4
            if conn.topic == "/carla/ego_vehicle/lidar":
                assert [f.name for f in m.fields] == ["x", "y", "z", "intensity"] and m.point_step == 16
                xyz = np.frombuffer(m.data, np.float32).reshape(-1, 4)[:, :3]
                assert np.abs(xyz[:, 2] + 2.5).min() < 0.05, "ground 2.5 m below the sensor"
            if conn.topic == "/clock":
                assert abs(m.clock.sec + m.clock.nanosec * 1e-9 - t * 1e-9) < 1e-6, "/clock equals the bag time"
    # REP-2011 type hashes in the metadata, as Jazzy's rosbag2 writes them, equal rosbags' own computation.
    import yaml

    ts = get_typestore(Stores.ROS2_JAZZY)
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]["topics_with_message_count"]
    hashes = {m["topic_metadata"]["type"]: m["topic_metadata"]["type_description_hash"] for m in meta}
    assert len(hashes) == 6 and all(h == ts.hash_rihs01(t) for t, h in hashes.items()), {t: (h, ts.hash_rihs01(t)) for t, h in hashes.items()}
    assert counts == {"/clock": 80, "/carla/ego_vehicle/speedometer": 80, "/carla/ego_vehicle/odometry": 80,
                      "/carla/ego_vehicle/rgb_front/image": 16, "/carla/ego_vehicle/lidar": 16, "/carla/ego_vehicle/waypoints": 1}
