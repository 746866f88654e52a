"""Quiet by default: a clean start with the shipped weights, a run with fresh inputs and a SIGINT print no WARN or
ERROR line (dependencies' harmless errors are lowered by the node's log filter, `src/ros/logging.rs`). Its own
module, so that no other test's participants share the domain."""
import re
import time

import pytest

import ros_peer as rp
from ros_peer import Stream, controls, planned

pytestmark = pytest.mark.skipif(not rp.in_own_netns(), reason="DDS tests run only inside their own network namespace")

LOUD = re.compile(r"^\[\S+ (WARN|ERROR)\s")


def test_a_clean_run_logs_no_warning_or_error(tmp_path):
    peer = rp.Peer(tmp_path)
    # The defaults: the node's own log filter (no RUST_LOG), the shipped weights (by absolute path, as the test runs
    # elsewhere), the expected rate of the 10 Hz stream below.
    node, log = rp.start_node_ready(peer, "-p", f"weights:={rp.ROOT / 'weights' / 'lite_lamps.safetensors'}", "-p", "expected_rate_hz:=10.0", env={"RUST_LOG": None})
    try:
        with Stream(peer, hz=10.0) as s:
            time.sleep(4.0)
            assert planned(s, controls(peer, time.monotonic() - 1.5)), "driving on fresh inputs:\n" + "".join(log[-20:])
            rc = rp.stop_node(node, timeout=10)
    finally:
        if node.poll() is None:
            node.kill()
        peer.running = False
    assert rc == 0, "".join(log[-20:])
    loud = [line for line in log if LOUD.match(line)]
    assert not loud, "a clean run logged:\n" + "".join(loud)
    assert any("endfuser node stopped" in line for line in log), "the log is the whole run:\n" + "".join(log[-20:])
    print(f"clean run: {len(log)} log lines, none WARN or ERROR")
