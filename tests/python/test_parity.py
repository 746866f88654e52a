"""Parity of the Rust/tch model with an independent PyTorch implementation (endfuser_torch/model.py), tensor by tensor,
through the `endfuser features` tool."""
import subprocess
from pathlib import Path

import pytest
import torch
import yaml
from safetensors.torch import load_file, save_file

from endfuser_torch import model as ref
from rust_cli import backbone_errors, close, endfuser, preset

ROOT = Path(__file__).resolve().parents[2]
BIN = ROOT / "target" / "release" / "endfuser"
TSV = ROOT / "tests" / "data" / "tfpp_backbone_state_dict.tsv"
torch.set_num_threads(2)








def inputs(cfg, seed, noise_n=None):
    g = torch.Generator().manual_seed(seed)
    h, w = cfg["backbone"]["image_size"]
    t = {
        "image": torch.rand(1, 3, h, w, generator=g) * 255.0,
        "lidar": torch.randint(0, 6, (1, 1, 256, 256), generator=g).float() / 5.0,
        "target_point": torch.tensor([[18.0, -3.5]]),
        "speed": torch.tensor([[4.2]]),
        # Read only by a model with use_discrete_command (the tfpp preset); the others ignore it.
        "command": ref.command_one_hot([4]),
    }
    if noise_n:
        t["noise"] = torch.randn(noise_n, 8, 2, generator=g)
    return t


def test_simple_regnet_matches_timm():
    """The plain RegNet used for non-timm widths is timm's regnety_032 when given its config."""
    import timm

    enc = preset("tfpp")["backbone"]["image_encoder"]
    a = ref.SimpleRegNet(3, enc).eval()
    b = timm.create_model("regnety_032", features_only=True, pretrained=False).eval()
    assert set(a.state_dict()) == set(b.state_dict())
    ref.randomize_(b, 1)
    a.load_state_dict(b.state_dict())
    x = torch.randn(1, 3, 64, 128)
    with torch.no_grad():
        ya, yb = a.stem(x), b.stem(x)
        for s in ["s1", "s2", "s3", "s4"]:
            ya, yb = getattr(a, s)(ya), getattr(b, s)(yb)
    close("regnet s4", ya, yb, 1e-5)


def test_tfpp_backbone_matches_timm_reference(tmp_path):
    cfg = preset("tfpp")
    model = ref.EnDfuserRef(cfg, use_timm=True).eval()
    ref.randomize_(model.backbone, 2)
    sd = {k: v.contiguous() for k, v in model.backbone.state_dict().items()}
    tsv_keys = [line.split("\t")[0] for line in TSV.read_text().splitlines()[1:]]
    assert sorted(sd) == sorted(tsv_keys), "the reference has exactly the TF++ state-dict names"
    save_file(sd, tmp_path / "tfpp_backbone.safetensors")
    x = inputs(cfg, 3)
    save_file(x, tmp_path / "in.safetensors")
    endfuser("features", "--init-random", "tfpp", "--backbone", tmp_path / "tfpp_backbone.safetensors",
             "--inputs", tmp_path / "in.safetensors", "--output", tmp_path / "out.safetensors", "--candidates", "2")
    got = load_file(tmp_path / "out.safetensors")
    with torch.no_grad():
        want = model.backbone(x["image"], x["lidar"])
    errs = backbone_errors(got, want)
    # fp32 parity, with the BatchNorms folded into the convolutions for inference.
    worst = max(errs, key=errs.get)
    assert errs[worst] <= 1e-5, f"{worst}: relative error {errs[worst]:.1e}"


@pytest.mark.parametrize("name,steps", [("lite", 2), ("lite", 4), ("lite_bev", 2)])
def test_lite_memory_and_ddim_candidates_match(tmp_path, name, steps):
    cfg = preset(name)
    model = ref.EnDfuserRef(cfg).eval()
    ref.randomize_(model, 4)
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, tmp_path / "m.safetensors")
    (tmp_path / "m.yaml").write_text(yaml.safe_dump(cfg))
    x = inputs(cfg, 5, noise_n=16)
    save_file(x, tmp_path / "in.safetensors")
    # Strict loading: this only succeeds if every PyTorch name matches a Rust parameter and vice versa.
    endfuser("features", "--weights", tmp_path / "m.safetensors", "--inputs", tmp_path / "in.safetensors",
             "--output", tmp_path / "out.safetensors", "--steps", steps)
    got = load_file(tmp_path / "out.safetensors")
    with torch.no_grad():
        bb = model.backbone(x["image"], x["lidar"])
        mem = model.memory(bb["lidar_features"], x["target_point"], x["speed"])
        cands = ref.ddim(model, mem, x["noise"], steps)
    close("memory", got["memory"], mem)
    close("candidates", got["candidates"], cands)
    if cfg["aux"]["bev_semantic"]:
        # The training-only BEV semantic head (TF++ names and layout; 11 classes at 256 x 256).
        close("bev_features", got["bev_features"], bb["bev_features"])
        with torch.no_grad():
            close("bev_semantic", got["bev_semantic"], model.bev_semantic(bb["bev_features"]))
        assert got["bev_semantic"].shape == (x["image"].shape[0], 11, 256, 256)
    else:
        assert "bev_semantic" not in got and "bev_features" not in got
    # The candidates are not all the same: the test would catch a sampler that ignores the noise.
    assert cands.std(0).mean() > 1e-3


def test_command_model_matches_and_reads_the_command(tmp_path):
    """TF++'s extra-sensor token (`use_discrete_command`): speed and the 6-way command one-hot, in both runtimes. The
    memory and the candidates match for two commands, and the command changes the speed token and nothing else."""
    cfg = preset("lite")
    cfg["denoiser"]["use_discrete_command"] = True
    model = ref.EnDfuserRef(cfg).eval()
    assert model.cond.speed_mlp[0].in_features == 7
    ref.randomize_(model, 6)
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, tmp_path / "m.safetensors")
    (tmp_path / "m.yaml").write_text(yaml.safe_dump(cfg))
    mems = {}
    for code in (1, 2):
        x = inputs(cfg, 7, noise_n=8)
        x["command"] = ref.command_one_hot([code])
        save_file(x, tmp_path / "in.safetensors")
        endfuser("features", "--weights", tmp_path / "m.safetensors", "--inputs", tmp_path / "in.safetensors",
                 "--output", tmp_path / "out.safetensors", "--steps", 2)
        got = load_file(tmp_path / "out.safetensors")
        with torch.no_grad():
            mem = model.encode(x["image"], x["lidar"], x["target_point"], x["speed"], x["command"])
            cands = ref.ddim(model, mem, x["noise"], 2)
        close("memory", got["memory"], mem)
        close("candidates", got["candidates"], cands)
        mems[code] = mem
    assert torch.equal(mems[1][:, :65], mems[2][:, :65])
    assert (mems[1][:, 65] - mems[2][:, 65]).abs().max() > 1e-3
    # Without the command the Rust runtime refuses instead of guessing one.
    x = inputs(cfg, 7)
    del x["command"]
    save_file(x, tmp_path / "in.safetensors")
    r = subprocess.run([str(BIN), "features", "--weights", str(tmp_path / "m.safetensors"), "--inputs", str(tmp_path / "in.safetensors"),
                        "--output", str(tmp_path / "out.safetensors")], capture_output=True, text=True)
    assert r.returncode != 0 and "no tensor `command`" in r.stderr and "use_discrete_command" in r.stderr, r.stderr


def test_command_one_hot_is_tfpps():
    """`command_to_one_hot`: codes 1..6 at index code − 1; VOID (−1) and anything else at LANEFOLLOW's index 3."""
    got = ref.command_one_hot([1, 2, 3, 4, 5, 6, -1, 0, 9])
    want = torch.zeros(9, 6)
    for row, idx in enumerate([0, 1, 2, 3, 4, 5, 3, 3, 3]):
        want[row, idx] = 1
    assert torch.equal(got, want)
