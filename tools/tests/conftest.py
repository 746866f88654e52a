"""The analysis tools are scripts in tools/, not a package: their tests import them from there."""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
