"""SIGTERM (as systemd, docker and ros2 launch send it): the node brakes, a reliable subscriber receives the final
brake, and the process exits 0. Its own module, so that no other test's participants share the domain."""
import signal
import time

import pytest

import test_node as tn
from test_failsafe import Stream, controls, is_brake, key, planned, start, assert_only_brakes

pytestmark = pytest.mark.skipif(not tn.in_own_netns(), reason="DDS tests run only inside their own network namespace")


def test_sigterm_publishes_a_final_brake_and_exits_zero(tmp_path):
    peer = tn.Peer(tmp_path)
    node, log = start(peer)
    try:
        with Stream(peer) as s:
            time.sleep(2.5)
            assert planned(s, controls(peer, time.monotonic() - 1.0)), "driving before the signal:\n" + "".join(log[-20:])
            t_sig = time.monotonic()
            node.send_signal(signal.SIGTERM)
            rc = node.wait(10)
        time.sleep(0.5)
    finally:
        if node.poll() is None:
            node.kill()
        peer.running = False
    assert rc == 0, "".join(log[-20:])
    after = controls(peer, t_sig)
    assert after and is_brake(after[-1][1]), f"the last control is a full brake: {after[-1:]}"
    stamps = {k for _, k in s.sent}
    first = next(t for t, c in after if is_brake(c) and key(c.header.stamp) not in stamps)
    assert_only_brakes(controls(peer, first), "shutdown")
    print(f"SIGTERM: exit {rc}, {len(controls(peer, first))} brakes received after the signal")
