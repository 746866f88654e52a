"""The streaming PyTorch loader (endfuser_torch/data.py) against the Rust sample set (src/samples.rs): a tiny `sim collect`
dataset is dumped by `endfuser samples` (its tensors, plain frames then camera-shift twins) and every sample
the loader yields is compared with its row; the route split is checked on hand-made route folders."""
import gzip
import json
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from safetensors.torch import load_file

from endfuser_torch import data as D
from rust_cli import endfuser

ROOT = Path(__file__).resolve().parents[2]
BIN = ROOT / "target" / "release" / "endfuser"
torch.set_num_threads(2)




@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """2 routes × 14 s (56 saved frames, 37 samples each) with BEV labels and the camera-shift copy, and the Rust
    sample set of it without and with the twins."""
    d = tmp_path_factory.mktemp("tfpp")
    data = d / "data"
    endfuser("sim", "collect", "--out", data, "--routes", 2, "--towns", 1, "--seconds", 14, "--jobs", 1)
    endfuser("samples", data, "--preset", "lite", "--out", d / "plain.safetensors")
    endfuser("samples", data, "--preset", "lite", "--shifted", "--out", d / "shifted.safetensors")
    hw = yaml.safe_load(endfuser("config", "lite"))["backbone"]["image_size"]
    return {"root": data, "hw": hw, "plain": load_file(d / "plain.safetensors"), "shifted": load_file(d / "shifted.safetensors")}


def report(capsys, line):
    with capsys.disabled():
        print(f"\n  [test_data] {line}", end="")


def compare(ds, rust, rows, visible):
    """Assert items `rows` of `ds` equal the Rust rows; returns the image differences (all values)."""
    diffs = []
    for k in rows:
        s = ds[k]
        assert s["image"].dtype == torch.uint8 and s["image"].shape == rust["image"][k].shape
        diffs.append((s["image"].int() - rust["image"][k].int()).abs().flatten())
        assert torch.equal(s["lidar"], rust["lidar"][k]), f"row {k}: lidar differs on {(s['lidar'] != rust['lidar'][k]).sum()} cells"
        for name in ("target_point", "speed", "command", "waypoints"):
            err = (s[name] - rust[name][k]).abs().max().item()
            assert err <= 1e-5, f"row {k}: {name} off by {err}"
            assert torch.equal(s[name], rust[name][k]), f"row {k}: {name} not bit-exact (max {err:.3g})"
        assert s["bev"].dtype == torch.int64
        assert torch.equal(s["bev"], D.bev_targets(rust["bev_semantics"][k], visible)), f"row {k}: BEV targets differ"
    return torch.cat(diffs)


def image_summary(d):
    d = d.float()
    return f"max {d.max().item():.0f}, mean {d.mean().item():.2e}, exact {100 * (d == 0).float().mean().item():.3f} %"


def test_plain_frames_are_the_rust_sample_rows(dataset, capsys):
    rust = dataset["plain"]
    routes = D.find_routes([dataset["root"]], all=True)
    assert len(routes) == 2 and all(r.frames == 56 for r in routes)
    ds = D.TfppDataset(routes, dataset["hw"])
    n = rust["image"].shape[0]
    assert len(ds) == ds.frames == n == 2 * 37, "56 saved frames: samples 10..47 per route"
    assert ds.bev, "every frame has its BEV label"
    visible = torch.from_numpy(D.camera_visible())
    d = compare(ds, rust, range(n), visible)
    report(capsys, f"{n} plain frames: lidar, labels, BEV bit-exact; image (exact decode) {image_summary(d)}")
    assert d.max().item() == 0, "the exact JPEG decode + libtorch resize is the Rust image bit for bit"
    # The raw BEV class ids, outside the camera mask too.
    for k in (0, n // 2, n - 1):
        r, i = ds.route_dirs[ds.route_of[k]], ds.frame_of[k]
        assert np.array_equal(D.read_bev_semantics(Path(r) / "bev_semantics" / f"{i:04d}.png"), rust["bev_semantics"][k].numpy())
    # PIL's libjpeg-turbo decode instead: not the Rust decoder, within a grey level at the lite size.
    pil = D.TfppDataset(routes, dataset["hw"], bev=False, jpeg="pil")
    d = torch.cat([(D.resize_image(D.read_rgb(Path(pil.route_dirs[pil.route_of[k]]) / "rgb" / f"{pil.frame_of[k]:04d}.jpg", "pil"), pil.image_hw).int()
                    - rust["image"][k].int()).abs().flatten() for k in range(n)])
    report(capsys, f"image with jpeg='pil' (libjpeg-turbo): {image_summary(d)}")
    assert d.max().item() <= 1


def test_full_size_images_are_the_rust_decode(dataset, tmp_path, capsys):
    """At the camera's own size (the tfpp preset, no resize) the image is the JPEG decode itself."""
    route = D.find_routes([dataset["root"]], all=True)[0]
    endfuser("samples", route.dir, "--preset", "tfpp", "--out", tmp_path / "full.safetensors")
    rust = load_file(tmp_path / "full.safetensors")["image"]
    ds = D.TfppDataset([route], (256, 1024), bev=False)
    assert rust.shape == (ds.frames, 3, 256, 1024)
    exact, pil = [], []
    for k in range(ds.frames):
        path = route.dir / "rgb" / f"{ds.frame_of[k]:04d}.jpg"
        exact.append((ds[k]["image"].int() - rust[k].int()).abs().flatten())
        pil.append((torch.from_numpy(D.read_rgb(path, "pil").transpose(2, 0, 1).astype(np.int32)) - rust[k].int()).abs().flatten())
    exact, pil = torch.cat(exact), torch.cat(pil)
    report(capsys, f"{ds.frames} full-size images: exact decode {image_summary(exact)}; jpeg='pil' {image_summary(pil)}")
    assert exact.max().item() == 0


def test_camera_shift_twins_are_the_rust_sample_rows(dataset, capsys):
    rust, plain = dataset["shifted"], dataset["plain"]
    n = plain["image"].shape[0]
    assert rust["image"].shape[0] == 2 * n
    for k in rust:
        assert torch.equal(rust[k][:n], plain[k]), f"{k}: the shifted dump's first rows are the plain frames"
    ds = D.TfppDataset(D.find_routes([dataset["root"]], all=True), dataset["hw"], twins=True)
    assert len(ds) == 2 * n and ds.frames == n
    d = compare(ds, rust, range(n, 2 * n), torch.from_numpy(D.camera_visible()))
    moved = (rust["waypoints"][n:] - rust["waypoints"][:n]).abs().max().item()
    report(capsys, f"{n} twins: lidar, labels, BEV bit-exact; image {image_summary(d)} (labels moved up to {moved:.2f} m)")
    assert d.max().item() == 0
    assert moved > 0.1, "the twins are moved into the shifted frame"
    with pytest.raises(ValueError):
        D.TfppDataset(D.find_routes([dataset["root"]], all=True), dataset["hw"]).get(0, shifted=True)


def test_dataloader_workers_yield_the_direct_items(dataset):
    ds = D.TfppDataset(D.find_routes([dataset["root"]], all=True), dataset["hw"], twins=True)
    rows = [0, 5, ds.frames - 1, ds.frames, ds.frames + 7, 2 * ds.frames - 1]
    loader = torch.utils.data.DataLoader(torch.utils.data.Subset(ds, rows), batch_size=3, num_workers=2, timeout=120)
    got = {k: torch.cat([b[k] for b in loader]) for k in ("image", "lidar", "target_point", "speed", "waypoints", "bev")}
    for j, k in enumerate(rows):
        s = ds[k]
        for name, t in got.items():
            assert torch.equal(t[j], s[name]), f"item {k}: {name}"


def write_gz_json(path, obj):
    path.parent.mkdir(parents=True, exist_ok=True)
    with gzip.open(path, "wt") as f:
        json.dump(obj, f)


def fake_route(root, rel, score=None, labels=None, frames=0):
    d = root / rel
    (d / "measurements").mkdir(parents=True)
    for i in range(frames):
        write_gz_json(d / "measurements" / f"{i:04d}.json.gz", {})
    if score is not None:
        res = {"scores": {"score_composed": score}}
        if labels:
            res["meta"] = {"labels": labels}
        write_gz_json(d / "results.json.gz", res)
    return d


def test_route_discovery_and_split_follow_the_rust_rule(tmp_path):
    r = tmp_path / "data"
    # Rust's find_routes: score_composed 100, or expert-rollout labels whatever the score, or anything with `all`;
    # sorted as paths, component by component ("R_1/..." before "R_1-x/...", though '-' < '/').
    A = fake_route(r, "s/R_1/route0", 100, frames=3)
    (A / "measurements" / "notes.txt").write_text("not a frame")
    fake_route(A, "nested", 100)  # inside a route folder: not searched
    B = fake_route(r, "s/R_1/route1", 100.0)
    C = fake_route(r, "s/R_1/route2", 50)
    D_ = fake_route(r, "s/R_1-x/route0", 100)
    E = fake_route(r, "s/R_10/route0", 100)
    F = fake_route(r, "s/R_2/route0", 100)
    G = fake_route(r, "s/R_2/route1", 50, labels=D.ROLLOUT_LABELS)
    H = fake_route(r, "s/R_2/route2")  # no results.json.gz
    I, J, K, L = (fake_route(r, f"t/route{i}", 100) for i in range(4))
    (r / "t" / "notes").mkdir()
    usable = [A, B, D_, E, F, G, I, J, K, L]
    every = [A, B, C, D_, E, F, G, H, I, J, K, L]
    assert [x.dir for x in D.find_routes([r])] == usable
    assert [x.dir for x in D.find_routes([r], all=True)] == every
    assert D.find_routes([r])[0].frames == 3
    assert [x.dir for x in D.find_routes([r / "s" / "R_2", r / "missing"])] == [F, G]

    # Every 10th route (i % 10 == 9) of the sorted list is held out; the stride goes to the training routes only.
    train, val = D.split_routes([r], frame_stride=3)
    assert [x.dir for x in val] == [L] and [x.dir for x in train] == usable[:9]
    assert all(x.stride == 3 for x in train) and all(x.stride == 1 for x in val)
    train, val = D.split_routes([r], all_routes=True)
    assert [x.dir for x in val] == [J] and [x.dir for x in train] == [x for x in every if x != J]
    # n is clamped to the route count (and to at least 2): 3 routes hold out the third, 1 route none.
    train, val = D.split_routes([r / "t" / "route0", r / "t" / "route1", r / "t" / "route2"])
    assert [x.dir for x in val] == [K] and [x.dir for x in train] == [I, J]
    train, val = D.split_routes([r / "t" / "route0"])
    assert val == [] and [x.dir for x in train] == [I]
    # Validation roots: all of their routes, whatever the score; the training routes are all of `data`.
    train, val = D.split_routes([r / "t"], [r / "s" / "R_1"])
    assert [x.dir for x in val] == [A, B, C] and [x.dir for x in train] == [I, J, K, L]
    with pytest.raises(ValueError, match="no training routes"):
        D.split_routes([r / "s" / "R_1" / "route2"])


def test_sample_indices_and_labels_follow_the_rust_reader():
    # The control after frame 20 disturbed: sample i's labels span the intervals after frames i..i+8, so 13..=20 go.
    ms = [{"expert_perturbed": False} for _ in range(40)]
    ms[20]["expert_perturbed"] = True
    assert D.sample_indices(ms) == list(range(10, 13)) + list(range(21, 31))
    assert D.sample_indices([{} for _ in range(40)]) == list(range(10, 31))
    assert list(D.sample_range(12)) == [] and list(D.sample_range(40)) == list(range(10, 31))
    # Expert-rollout labels replace the driven future; a null rollout drops the sample, a malformed one is refused.
    wps = [[k, -0.5 * k] for k in range(1, 9)]
    eye = [[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]]
    ms = [{"ego_matrix": eye, "expert_perturbed": True, "expert_waypoints": wps} for _ in range(40)]
    ms[15]["expert_waypoints"] = None
    assert D.sample_indices(ms) == [i for i in range(10, 31) if i != 15]
    assert D.frame_labels(ms, 12).tolist()[7] == [8.0, -4.0]
    assert D.waypoint_labels(ms, 12).tolist()[7] == [0.0, 0.0]
    ms[12]["expert_waypoints"] = wps[:7]
    with pytest.raises(ValueError, match="frame 12's expert_waypoints"):
        D.frame_labels(ms, 12, "route_x")
    # Driving along world +y at 1 m per frame: the labels are 1, 2, ... m ahead.
    c, s = np.cos(np.pi / 2), np.sin(np.pi / 2)
    ms = [{"ego_matrix": [[c, -s, 0, 5.0], [s, c, 0, 10.0 + i], [0, 0, 1, 0], [0, 0, 0, 1]]} for i in range(10)]
    w = D.waypoint_labels(ms, 0)
    assert np.allclose(w, [[k, 0] for k in range(1, 9)], atol=1e-5)
    # The camera-shift frame: 1 m right, turned 90° clockwise.
    assert np.allclose(D.into_shifted_frame([[0, 1], [0, 3], [1, 1]], 1.0, 90.0), [[0, 0], [2, 0], [0, -1]], atol=1e-5)
    assert np.allclose(D.into_shifted_frame([10.0, 0.0], 0.5, 0.0), [10.0, -0.5])


def test_lidar_histogram_and_camera_mask_by_hand():
    # tfpp.md §3: (x=10, y=−5) at 1 m → row 108, col 168; below 0.2 m is ground; ±32 m, upper edge inclusive;
    # counts clip at 5. A point at exactly 0.2 m counts: the sample set's trip through the LiDAR frame, (z − 2.5) + 2.5 in
    # float32, lands it one step above the split.
    pts = np.array([[10, -5, 1.0]] + [[0.1, -0.1, 1.0]] * 7 + [[3, 0, 0.2], [3, 1, 0.19], [40, 0, 1], [32, -32, 1], [0.1, 0.1, 1]], np.float32)
    h = D.lidar_histogram(pts)
    assert h.shape == (1, 256, 256) and h.dtype == np.uint8
    got = {(int(r), int(c)): int(h[0, r, c]) for r, c in zip(*np.nonzero(h[0]))}
    assert got == {(108, 168): 1, (127, 128): 5, (128, 140): 1, (0, 255): 1, (128, 128): 1}
    m = D.camera_visible()
    assert abs(m.mean() - 0.348) < 0.005
    assert m[128, 200] and not m[128, 60] and not m[20, 140]
