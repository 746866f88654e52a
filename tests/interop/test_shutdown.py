"""SIGTERM (as systemd, docker and ros2 launch send it): the node brakes, a reliable subscriber receives the final
brake, and the process exits 0. Its own module, so that no other test's participants share the domain."""
import signal
import time

import pytest

import ros_peer as rp
from ros_peer import Stream, assert_only_brakes, controls, is_brake, key, planned

pytestmark = pytest.mark.skipif(not rp.in_own_netns(), reason="DDS tests run only inside their own network namespace")


def test_sigterm_publishes_a_final_brake_and_exits_zero(tmp_path):
    peer = rp.Peer(tmp_path)
    # test_failsafe.py's node: the lite preset with seeded weights, rule off, a 0.3 s plan deadline.
    node, log = rp.start_node_ready(peer, "-p", "init_random_preset:=lite", "-p", "safety_rule:=false", "-p", "torch_threads:=1",
                                    "-p", "expected_rate_hz:=10.0", "-p", "plan_timeout_s:=0.3")
    try:
        with Stream(peer) as s:
            time.sleep(2.5)
            assert planned(s, controls(peer, time.monotonic() - 1.0)), "driving before the signal:\n" + "".join(log[-20:])
            t_sig = time.monotonic()
            rc = rp.stop_node(node, signal.SIGTERM, timeout=10)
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
    # A plan in flight as the signal came may still arrive just after it; from 0.1 s on, only brakes.
    assert_only_brakes(controls(peer, max(first, t_sig + 0.1)), "shutdown")
    print(f"SIGTERM: exit {rc}, {len(controls(peer, first))} brakes received after the signal")
