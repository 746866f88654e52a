"""The DDS peer side of these tests (message types, the node process, readers and writers, waiting) is
tools/ros_peer.py, shared with the demo and the benchmarks."""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tools"))
