"""The PyTorch trainer (endfuser_torch.train) against the Rust trainer and against itself: the same loss on the
same batch and noise, 2-process DDP equal to 1 process with the same global batch, a resumed run equal to an
uninterrupted one, and an export the Rust runtime reproduces."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import yaml
from safetensors.torch import load_file, save_file

from endfuser_torch import model as ref

ROOT = Path(__file__).resolve().parents[2]
BIN = ROOT / "target" / "release" / "endfuser"
PY = sys.executable
torch.set_num_threads(2)


def preset(name):
    return yaml.safe_load(subprocess.run([str(BIN), "config", name], check=True, capture_output=True, text=True).stdout)


@pytest.mark.parametrize("m", [1, 3])
def test_x0_loss_equals_the_rust_trainers(tmp_path, m):
    """`endfuser features` evaluates the Rust trainer's loss (src/train/loss.rs `x0_loss`) on given labels, steps and
    noises; the PyTorch loss on the same weights and inputs must agree."""
    cfg = preset("lite")
    net = ref.EnDfuserRef(cfg).eval()
    ref.randomize_(net, 11)
    save_file({k: v.contiguous() for k, v in net.state_dict().items()}, tmp_path / "m.safetensors")
    (tmp_path / "m.yaml").write_text(yaml.safe_dump(cfg))
    g = torch.Generator().manual_seed(5)
    b = 3
    h, w = cfg["backbone"]["image_size"]
    x = {"image": torch.rand(b, 3, h, w, generator=g) * 255, "lidar": torch.randint(0, 6, (b, 1, 256, 256), generator=g).float() / 5,
         "target_point": torch.randn(b, 2, generator=g) * 10, "speed": torch.rand(b, 1, generator=g) * 8,
         "waypoints": torch.cumsum(torch.rand(b, 8, 2, generator=g), 1) * 2,
         # steps across the whole schedule, the ends included
         "k": torch.tensor([0, 57, cfg["diffusion"]["train_steps"] - 1]), "eps": torch.randn(b * m, 8, 2, generator=g)}
    save_file(x, tmp_path / "in.safetensors")
    subprocess.run([str(BIN), "features", "--weights", str(tmp_path / "m.safetensors"), "--inputs", str(tmp_path / "in.safetensors"),
                    "--output", str(tmp_path / "out.safetensors")], check=True, capture_output=True)
    rust = load_file(tmp_path / "out.safetensors")["x0_loss"].item()
    with torch.no_grad():
        mem = net.encode(x["image"], x["lidar"], x["target_point"], x["speed"])
        torch_loss = ref.x0_loss(net, mem, x["waypoints"], x["k"], x["eps"]).item()
        # The tolerance discriminates: another noise draw moves the loss by far more than it allows.
        other = ref.x0_loss(net, mem, x["waypoints"], x["k"], torch.randn(b * m, 8, 2, generator=g)).item()
    print(f"m={m}: Rust {rust:.7f}, PyTorch {torch_loss:.7f}, relative difference {abs(rust - torch_loss) / rust:.1e}")
    assert abs(rust - torch_loss) <= 1e-5 * rust
    assert abs(other - torch_loss) > 10 * 1e-5 * torch_loss
