"""tools/add_command_input.py on the shipped lite weights: the Rust runtime loads the result as a command model, and
for every command it computes what the shipped weights compute (the new columns are zero)."""
import pytest
import torch
from safetensors.torch import load_file, save_file

import add_command_input as A
from endfuser_torch.export import rel_err
from rust_runtime import ROOT, features, lite_inputs


def test_the_warm_start_computes_what_the_shipped_weights_do(tmp_path):
    A.add_command_input(ROOT / "weights" / "lite.safetensors", tmp_path / "cmd.safetensors")
    sd = load_file(tmp_path / "cmd.safetensors")
    assert sd[A.KEY].shape == (96, 7) and torch.all(sd[A.KEY][:, 1:] == 0)
    x = lite_inputs()
    save_file(x, tmp_path / "plain.safetensors")
    want = features(ROOT / "weights" / "lite.safetensors", tmp_path / "plain.safetensors", tmp_path / "want.safetensors")
    for code in (1, 2, 4):
        one_hot = torch.zeros(1, 6)
        one_hot[0, code - 1] = 1
        save_file({**x, "command": one_hot}, tmp_path / "in.safetensors")
        got = features(tmp_path / "cmd.safetensors", tmp_path / "in.safetensors", tmp_path / "got.safetensors")
        for name in ("memory", "candidates"):
            err = rel_err(got[name], want[name])
            assert err <= 1e-6, f"command {code}: {name} differs by {err:.1e} relative"
    # A second pass refuses: the model already reads the command.
    with pytest.raises(SystemExit, match="already reads"):
        A.add_command_input(tmp_path / "cmd.safetensors", tmp_path / "again.safetensors")
