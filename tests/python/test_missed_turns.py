"""launch_scripts/missed_turns.py's pooled table: turns counted by side and entry speed, by hand."""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "launch_scripts"))
import missed_turns  # noqa: E402


def test_by_entry_speed_by_hand():
    turn = lambda side, v, missed: {"side": side, "entry_speed": v, "missed": missed}
    rows = [turn("left", 1.0, True), turn("left", 2.9, False), turn("left", 3.0, True), turn("right", 5.0, False),
            turn("right", 0.2, True), turn("right", 4.0, False)]
    assert missed_turns.by_entry_speed(rows) == {("left", "slow"): [1, 1], ("left", "fast"): [0, 1],
                                                 ("right", "slow"): [0, 1], ("right", "fast"): [2, 0]}
