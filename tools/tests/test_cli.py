"""Every analysis script that takes positional arguments answers --help and a wrong count with its usage, not a
traceback."""
import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

TOOLS = Path(__file__).resolve().parents[1]
SCRIPTS = sorted(p for p in TOOLS.glob("*.py") if "from cli import positional" in p.read_text())


def test_the_scripts_use_it():
    assert len(SCRIPTS) >= 14


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.name)
def test_help_and_a_wrong_count(script):
    ok = subprocess.run([sys.executable, str(script), "--help"], capture_output=True, text=True, timeout=60)
    assert ok.returncode == 0 and "Traceback" not in ok.stderr
    doc = ast.get_docstring(ast.parse(script.read_text()))
    assert ok.stderr.strip() == doc.strip()
    bad = subprocess.run([sys.executable, str(script), *["x"] * 9], capture_output=True, text=True, timeout=60)
    if re.search(r"positional\(__doc__, \d+, \d+\)", script.read_text()):  # the others take any number of runs
        assert bad.returncode == 2 and "Traceback" not in bad.stderr, bad.stderr
