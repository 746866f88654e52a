"""tools/add_bev_head.py on the shipped lite weights: the Rust runtime loads the result, plans exactly as the shipped
weights do, and its new BEV head computes what PyTorch computes on the same file."""
import pytest
import torch
import yaml
from safetensors.torch import load_file, save_file

import add_bev_head as A
from endfuser_torch import model as M
from endfuser_torch.export import rel_err
from rust_runtime import ROOT, features, lite_inputs


def test_the_warm_start_plans_as_before_and_its_head_matches_pytorch(tmp_path):
    start = tmp_path / "bev.safetensors"
    A.add_bev_head(ROOT / "weights" / "lite.safetensors", start, seed=3)
    cfg = yaml.safe_load(start.with_suffix(".yaml").read_text())
    assert cfg["aux"]["bev_semantic"] and cfg["backbone"]["bev_fpn"] and cfg["backbone"]["bev_channels"] == 32
    x = lite_inputs()
    save_file(x, tmp_path / "in.safetensors")
    want = features(ROOT / "weights" / "lite.safetensors", tmp_path / "in.safetensors", tmp_path / "want.safetensors")
    got = features(start, tmp_path / "in.safetensors", tmp_path / "got.safetensors")
    for name in ("memory", "candidates"):
        assert torch.equal(got[name], want[name]), name
    net = M.EnDfuserRef(cfg).eval()
    net.load_state_dict(load_file(start))
    with torch.no_grad():
        bev = net.bev_semantic(net.backbone(x["image"], x["lidar"])["bev_features"])
    assert bev.abs().max() > 0
    assert rel_err(got["bev_semantic"], bev) <= 1e-5
    # The head is the seed's: another seed gives other weights.
    A.add_bev_head(ROOT / "weights" / "lite.safetensors", tmp_path / "other.safetensors", seed=4)
    key = "bev_semantic_decoder.2.weight"
    assert not torch.equal(load_file(start)[key], load_file(tmp_path / "other.safetensors")[key])
    with pytest.raises(SystemExit, match="already has"):
        A.add_bev_head(start, tmp_path / "again.safetensors")
