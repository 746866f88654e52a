"""The TF++ checkpoint converter (endfuser_torch.convert_tfpp) on checkpoints laid out as carla_garage's train.py
leaves them: the converted backbone, loaded by the Rust runtime, reproduces the independent PyTorch reference's
forward; what our backbone cannot represent is refused with the setting or tensor named and nothing written."""
import hashlib
import importlib.util
import json
import os
import pickle
import shutil
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from safetensors.torch import load_file, save_file

from endfuser_torch import convert_tfpp
from endfuser_torch import model as ref
from rust_cli import backbone_errors, endfuser

ROOT = Path(__file__).resolve().parents[2]
BIN = ROOT / "target" / "release" / "endfuser"
BACKBONE_TSV = ROOT / "tests" / "data" / "tfpp_backbone_state_dict.tsv"
FULL_TSV = "tfpp_wp_full_model_state_dict.tsv"
DTYPES = {"float32": torch.float32, "int64": torch.int64}
torch.set_num_threads(2)






def tsv_rows(path):
    """[(key, shape, dtype)] of a state-dict listing (key, shape, numel, dtype)."""
    rows = []
    for line in Path(path).read_text().splitlines()[1:]:
        key, shape, numel, dtype = line.split("\t")
        shape = tuple(json.loads(shape))
        assert int(np.prod(shape)) == int(numel), line
        rows.append((key, shape, DTYPES[dtype]))
    return rows


def full_tsv():
    for p in [ROOT / "tests" / "data" / FULL_TSV, ROOT.parent / "shared" / "reference" / FULL_TSV]:
        if p.is_file():
            return p
    pytest.fail(f"{FULL_TSV} is neither in tests/data nor in ../shared/reference")


# ---------------------------------------------------------------- carla_garage's run folder
class Nested:
    """Some other carla_garage object the config refers to."""

    def __init__(self):
        self.name = "PDM-Lite"
        self.horizon = np.float64(2.0)


class GlobalConfig:
    """Stands for carla_garage's config.GlobalConfig: pickled under the module name `config`, which nothing here can
    import, so the converter has to read it without the class."""

    def __init__(self, **overrides):
        self.camera_width, self.camera_height, self.camera_fov = 1024, 256, 110
        self.use_ground_plane = False
        self.lidar_seq_len = 1
        self.image_architecture = self.lidar_architecture = "regnety_032"
        self.pixels_per_meter, self.min_x, self.max_x, self.min_y, self.max_y = 4.0, -32, 32, -32, 32
        self.lidar_split_height, self.hist_max_per_pixel = 0.2, 5
        self.normalize_imagenet = True
        self.camera_pos = [-1.5, 0.0, 2.0]
        self.carla_fps = np.int64(20)
        self.bev_valid = np.zeros((2, 3), dtype=np.float32)
        self.lr = 3e-4
        self.expert = Nested()
        self.__dict__.update(overrides)
        self.img_vert_anchors, self.img_horz_anchors = self.camera_height // 32, self.camera_width // 32
        self.lidar_vert_anchors = self.lidar_horz_anchors = 8


def write_config_pickle(path, **overrides):
    assert importlib.util.find_spec("config") is None, "a `config` module is importable here; the test needs none"
    fake = types.ModuleType("config")
    fake.GlobalConfig, fake.Nested = GlobalConfig, Nested
    sys.modules["config"] = fake
    GlobalConfig.__module__ = Nested.__module__ = "config"
    try:
        data = pickle.dumps(GlobalConfig(**overrides), protocol=4)
    finally:
        del sys.modules["config"]
        GlobalConfig.__module__ = Nested.__module__ = __name__
    assert b"GlobalConfig" in data and b"config" in data
    path.write_bytes(data)


def write_args_txt(path, **overrides):
    args = {"id": "tfpp_wp", "epochs": 31, "lr": 0.0003, "batch_size": 8, "setting": "all", "use_wp_gru": 1,
            "use_controller_input_prediction": 0, "image_architecture": "regnety_032", "lidar_architecture": "regnety_032",
            "use_velocity": 1, "lidar_seq_len": 1, "use_ground_plane": 0, "logdir": "/logs/tfpp_wp"}
    path.write_text(json.dumps({**args, **overrides}))


def run_folder(where, pth, pickle_overrides=None, args_overrides=None, pth_name="model_0030.pth"):
    """A logdir with `pth` (a state dict to save, or an existing .pth to link) and its config files."""
    where.mkdir(parents=True)
    if isinstance(pth, Path):
        (where / pth_name).symlink_to(pth)
    else:
        torch.save(pth, where / pth_name)
    if pickle_overrides is not None:
        write_config_pickle(where / "config.pickle", **pickle_overrides)
    if args_overrides is not None:
        write_args_txt(where / "args.txt", **args_overrides)
    return where


def outputs(out):
    return [out, out.with_suffix(".yaml"), out.with_suffix(".json")]


class RunsCode:
    """Would run a shell command when unpickled by a plain pickle.load."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def test_config_pickle_is_read_without_its_classes_or_code(tmp_path):
    marker = tmp_path / "ran"
    write_config_pickle(tmp_path / "config.pickle", camera_width=512, hook=RunsCode(marker))
    attrs, cls = convert_tfpp.read_config_pickle(tmp_path / "config.pickle")
    assert cls == "config.GlobalConfig" and "config" not in sys.modules
    assert not marker.exists(), "the unpickler ran a function named in the pickle"
    assert attrs["camera_width"] == 512 and attrs["img_horz_anchors"] == 16 and attrs["image_architecture"] == "regnety_032"
    assert attrs["carla_fps"] == 20 and attrs["bev_valid"].shape == (2, 3)
    assert attrs["expert"].name == "PDM-Lite" and attrs["expert"].horizon == 2.0


def test_non_finite_tensors_are_named():
    t = {"a": torch.tensor([1.0, float("nan")]), "b": torch.tensor([float("inf")]), "c": torch.zeros(3), "d": torch.zeros((), dtype=torch.int64)}
    assert convert_tfpp.non_finite(t) == ["tensor a: holds NaN or Inf", "tensor b: holds NaN or Inf"]


def test_pth_with_more_than_tensors_needs_unsafe_load(tmp_path):
    torch.save({"backbone.stem": torch.zeros(1), "trainer": Nested()}, tmp_path / "model_0001.pth")
    out = tmp_path / "out" / "b.safetensors"
    with pytest.raises(SystemExit) as e:
        convert_tfpp.convert([str(tmp_path), "--out", str(out)])
    assert "weights_only" in str(e.value.code) and "--unsafe-load" in str(e.value.code)
    with pytest.raises(SystemExit) as e:
        convert_tfpp.convert([str(tmp_path), "--out", str(out), "--unsafe-load"])
    assert "not a state dict" in str(e.value.code)
    assert not out.parent.exists()


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    d = tmp_path_factory.mktemp("convert")
    yield d
    shutil.rmtree(d, ignore_errors=True)  # ~3 GB of checkpoints


@pytest.fixture(scope="module")
def tfpp(scratch):
    """A TF++ WP checkpoint: every key of the full-model listing, the backbone from the randomized reference."""
    cfg = yaml.safe_load(endfuser("config", "tfpp"))
    backbone = ref.EnDfuserRef(cfg, use_timm=True).backbone.eval()
    ref.randomize_(backbone, 21)
    bsd = backbone.state_dict()
    for k, v in bsd.items():
        if v.dtype == torch.int64:
            v.fill_(4321)  # the BatchNorm counters must come through unchanged too
    rows = tsv_rows(full_tsv())
    assert {k[len("backbone."):] for k, _, _ in rows if k.startswith("backbone.")} == set(bsd)
    g = torch.Generator().manual_seed(22)
    sd = {}
    for key, shape, dtype in rows:
        if key.startswith("backbone."):
            t = bsd[key[len("backbone."):]]
            assert (tuple(t.shape), t.dtype) == (shape, dtype), key
        elif dtype.is_floating_point:
            t = 0.02 * torch.randn(shape, generator=g)
        else:
            t = torch.randint(0, 100, shape, generator=g, dtype=dtype)
        sd[key] = t
    run = run_folder(scratch / "run", sd, pickle_overrides={}, args_overrides={})
    heads = sum(not k.startswith("backbone.") for k, _, _ in rows)
    return types.SimpleNamespace(cfg=cfg, backbone=backbone, sd=sd, run=run, pth=run / "model_0030.pth", heads=heads)


@pytest.fixture(scope="module")
def converted(tfpp, scratch):
    """The command line on the logdir, as a user runs it."""
    out = scratch / "out" / "tfpp_backbone.safetensors"
    r = subprocess.run([sys.executable, "-m", "endfuser_torch.convert_tfpp", str(tfpp.run), "--out", str(out)],
                       cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    print(r.stderr)
    return out


def test_converted_backbone_matches_reference(tfpp, converted, tmp_path):
    prov = json.loads(converted.with_suffix(".json").read_text())
    assert prov["source_sha256"] == hashlib.sha256(tfpp.pth.read_bytes()).hexdigest()
    assert prov["dropped_keys"] == tfpp.heads
    assert {"join", "wp_decoder", "extra_sensor_encoder", "bev_semantic_decoder"} <= set(prov["dropped_by_module"])
    assert all(s["from"] == "config.pickle" for s in prov["settings"].values())
    assert yaml.safe_load(converted.with_suffix(".yaml").read_text()) == tfpp.cfg

    got = load_file(converted)
    assert sorted((k, tuple(v.shape), v.dtype) for k, v in got.items()) == sorted(tsv_rows(BACKBONE_TSV))
    bsd = tfpp.backbone.state_dict()
    assert all(torch.equal(got[k], bsd[k]) for k in got)

    x = {
        "image": torch.rand(1, 3, 256, 1024, generator=torch.Generator().manual_seed(23)) * 255.0,
        "lidar": torch.randint(0, 6, (1, 1, 256, 256), generator=torch.Generator().manual_seed(24)).float() / 5.0,
        "target_point": torch.tensor([[18.0, -3.5]]),
        "speed": torch.tensor([[4.2]]),
        "command": ref.command_one_hot([4]),  # the tfpp preset reads TF++'s driving command
    }
    save_file(x, tmp_path / "in.safetensors")
    endfuser("features", "--init-random", "tfpp", "--backbone", converted, "--inputs", tmp_path / "in.safetensors",
             "--output", tmp_path / "out.safetensors", "--candidates", 2, "--threads", 2)
    rust = load_file(tmp_path / "out.safetensors")
    with torch.no_grad():
        want = tfpp.backbone(x["image"], x["lidar"])
    backbone_errors(rust, want)


def test_module_prefix_and_args_txt_only(tfpp, converted, scratch, capsys):
    """A DDP-wrapped save with only args.txt beside it, given as a .pth path: the same tensors."""
    run = run_folder(scratch / "ddp", {f"module.{k}": v for k, v in tfpp.sd.items()}, args_overrides={})
    out = scratch / "ddp_out" / "b.safetensors"
    prov = convert_tfpp.convert([str(run / "model_0030.pth"), "--out", str(out)])
    assert out.read_bytes() == converted.read_bytes()
    assert out.with_suffix(".yaml").read_text() == converted.with_suffix(".yaml").read_text()
    assert prov["stripped_prefix"] == "module.backbone."
    assert prov["settings"]["use_ground_plane"] == {"value": False, "from": "args.txt"}
    assert prov["settings"]["camera_width"] == {"value": 1024, "from": "default"}
    assert "does not state camera_width" in capsys.readouterr().err


def test_ensemble_folder_needs_pth(tfpp, converted, scratch):
    run = run_folder(scratch / "ensemble", tfpp.pth, pickle_overrides={}, pth_name="model_0029.pth")
    (run / "model_0030.pth").symlink_to(tfpp.pth)
    out = scratch / "ensemble_out" / "b.safetensors"
    with pytest.raises(SystemExit) as e:
        convert_tfpp.convert([str(run), "--out", str(out)])
    msg = str(e.value.code)
    print(msg)
    assert all(s in msg for s in ["model_0029.pth", "model_0030.pth", "--pth"])
    assert not any(p.exists() for p in outputs(out))
    convert_tfpp.convert([str(run), "--pth", "model_0030.pth", "--out", str(out)])
    assert out.read_bytes() == converted.read_bytes()


def test_camera_size_sets_image_size_and_anchors(tfpp, scratch):
    """A 512 x 128 camera: 4 x 16 image tokens in every fusion position embedding, and a config that says so."""
    sd = dict(tfpp.sd)
    for i in range(4):
        k = f"backbone.transformers.{i}.pos_emb"
        sd[k] = torch.randn(1, 4 * 16 + 8 * 8, sd[k].shape[2])
    run = run_folder(scratch / "camera", sd, pickle_overrides={"camera_width": 512, "camera_height": 128})
    out = scratch / "camera_out" / "b.safetensors"
    prov = convert_tfpp.convert([str(run), "--out", str(out)])
    cfg = yaml.safe_load(out.with_suffix(".yaml").read_text())
    assert cfg["backbone"].pop("image_size") == [128, 512] and cfg["backbone"].pop("img_anchors") == [4, 16]
    want = json.loads(json.dumps(tfpp.cfg))
    del want["backbone"]["image_size"], want["backbone"]["img_anchors"]
    assert cfg == want, "nothing but the image size and anchors changes"
    assert prov["config_adjusted"] == {"image_size": [128, 512], "img_anchors": [4, 16]}
    got = load_file(out)
    shapes = {k: (1, 128, s[2]) if k.endswith("pos_emb") else s for k, s, _ in tsv_rows(BACKBONE_TSV)}
    assert {k: tuple(v.shape) for k, v in got.items()} == shapes
    assert all(torch.equal(got[k], sd[f"backbone.{k}"]) for k in got)


@pytest.fixture(scope="module")
def two_channel_pth(tfpp, scratch):
    """The checkpoint of a run with the ground plane on: the LiDAR stem takes [below, above]."""
    sd = dict(tfpp.sd)
    k = "backbone.lidar_encoder.stem.conv.weight"
    sd[k] = torch.randn(32, 2, 3, 3)
    torch.save(sd, scratch / "two_channel.pth")
    return scratch / "two_channel.pth"


@pytest.fixture(scope="module")
def wrong_shape_pth(tfpp, scratch):
    sd = dict(tfpp.sd)
    k = "backbone.transformers.1.blocks.0.mlp.0.weight"
    sd[k] = sd[k][:-8].clone()
    torch.save(sd, scratch / "wrong_shape.pth")
    return scratch / "wrong_shape.pth"


REFUSALS = {
    # case: (checkpoint, config.pickle overrides, args.txt overrides, what the message must name)
    # The stem agrees with this config, so the setting is the one reason given.
    "ground_plane": ("two_channel", {"use_ground_plane": True}, {"use_ground_plane": 1}, ["use_ground_plane=True"]),
    "stem_contradicts_config": ("two_channel", {}, None, ["lidar_encoder.stem.conv.weight", "contradicts"]),
    "resnet34": ("good", {"image_architecture": "resnet34"}, {}, ["image_architecture='resnet34'"]),
    "wrong_shape": ("wrong_shape", {}, {}, ["tensor transformers.1.blocks.0.mlp.0.weight: shape"]),
    "camera_without_matching_tensors": ("good", {"camera_width": 512, "camera_height": 128}, None,
                                        ["transformers.0.pos_emb", "camera 512x128"]),
}


@pytest.mark.parametrize("case", sorted(REFUSALS))
def test_refusals(case, request, tfpp, scratch):
    which, pickle_overrides, args_overrides, names = REFUSALS[case]
    pth = {"good": tfpp.pth, "two_channel": None, "wrong_shape": None}[which] or request.getfixturevalue(f"{which}_pth")
    run = run_folder(scratch / case, pth, pickle_overrides, args_overrides)
    out = scratch / f"{case}_out" / "b.safetensors"
    if case == "resnet34":
        # Once through the command line, for its exit status.
        r = subprocess.run([sys.executable, "-m", "endfuser_torch.convert_tfpp", str(run), "--out", str(out)],
                           cwd=ROOT, capture_output=True, text=True)
        code, msg = r.returncode, r.stderr
    else:
        with pytest.raises(SystemExit) as e:
            convert_tfpp.convert([str(run), "--out", str(out)])
        code = msg = e.value.code
    print(msg)
    assert code not in (0, None)
    assert all(n in msg for n in names), msg
    assert (case == "stem_contradicts_config") == ("contradicts" in msg), msg
    assert not any(p.exists() for p in outputs(out))
    assert not out.parent.exists() or not any(out.parent.iterdir())
