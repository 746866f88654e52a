"""The analysis tools are scripts in tools/, not a package: their tests import them from there, and the PyTorch
reference (endfuser_torch) from the repository root."""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(1, str(Path(__file__).resolve().parents[2]))
