"""The Rust runtime as the tools' tests call it: `endfuser features` on a weights file and a saved input."""
import subprocess
from pathlib import Path

from safetensors.torch import load_file

ROOT = Path(__file__).resolve().parents[2]
BIN = ROOT / "target" / "release" / "endfuser"


def features(weights, inputs, out):
    """Run the release binary's forward (2 DDIM steps) and return its outputs (memory, candidates, ...)."""
    subprocess.run([str(BIN), "features", "--weights", str(weights), "--inputs", str(inputs), "--output", str(out), "--steps", "2"],
                   check=True, capture_output=True)
    return load_file(out)
