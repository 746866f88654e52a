"""The Rust runtime as the tools' tests call it: `endfuser features` on a weights file and a saved input."""
import subprocess
from pathlib import Path

import torch
from safetensors.torch import load_file

ROOT = Path(__file__).resolve().parents[2]
BIN = ROOT / "target" / "release" / "endfuser"


def lite_inputs(seed=0):
    """One frame at the `lite` sizes (camera 128 x 512, LiDAR BEV 256 x 256) and 16 candidates' noise."""
    g = torch.Generator().manual_seed(seed)
    return {"image": torch.rand(1, 3, 128, 512, generator=g) * 255, "lidar": torch.randint(0, 6, (1, 1, 256, 256), generator=g).float() / 5,
            "target_point": torch.tensor([[14.0, 5.0]]), "speed": torch.tensor([[3.0]]), "noise": torch.randn(16, 8, 2, generator=g)}


def features(weights, inputs, out):
    """Run the release binary's forward (2 DDIM steps) and return its outputs (memory, candidates, ...)."""
    subprocess.run([str(BIN), "features", "--weights", str(weights), "--inputs", str(inputs), "--output", str(out), "--steps", "2"],
                   check=True, capture_output=True)
    return load_file(out)
