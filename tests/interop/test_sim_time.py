"""use_sim_time: with /clock paused, silent inputs are not stale; once /clock moves past the timeout they are.
Diagnostics are stamped with sim time. Runs in its own network namespace, like test_node.py."""
import threading
import time

import pytest
from cyclonedds.core import Policy, Qos
from cyclonedds.pub import DataWriter
from cyclonedds.topic import Topic
from cyclonedds.util import duration

import test_node as tn

pytestmark = pytest.mark.skipif(not tn.in_own_netns(), reason="DDS tests run only inside their own network namespace")


def test_input_ages_follow_sim_time(tmp_path):
    peer = tn.Peer(tmp_path)
    clock_w = DataWriter(peer.dp, Topic(peer.dp, "rt/clock", peer.T.get("rosgraph_msgs/msg/Clock")), Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(1)))
    sim = {"t": 100.0, "run": True}

    def tick():
        while sim["run"]:
            ns = int(sim["t"] * 1e9)
            clock_w.write(peer.msg("rosgraph_msgs/msg/Clock", clock=peer.msg("builtin_interfaces/msg/Time", sec=ns // 10**9, nanosec=ns % 10**9)))
            time.sleep(0.02)

    threading.Thread(target=tick, daemon=True).start()
    node, log = tn.start_node("-p", "init_random_preset:=lite", "-p", "use_sim_time:=true", "-p", "torch_threads:=1")
    try:
        deadline = time.monotonic() + 30
        while not peer.take("diagnostics") and time.monotonic() < deadline:
            time.sleep(0.1)
        # One full set of inputs at sim time 100 s (replayed from a one-second bag), then silence.
        bag = tmp_path / "one"
        tn.make_bag(peer.ts, bag, 1.0, int(100e9))
        tn.replay(peer, bag)
        t_quiet = time.monotonic()
        time.sleep(2.0)  # 2 s of wall time, 0 s of sim time
        paused = [a for t, a in tn.peer_items(peer, "diagnostics") if t > t_quiet + 0.8]
        assert paused, "diagnostics while the clock is paused"
        st, vals = tn.diag_values(paused[-1], ": inputs")
        assert st.level != 2, f"paused clock: inputs must not be stale ({st.message}, {vals})"
        assert paused[-1].header.stamp.sec == 100, "diagnostics are stamped with sim time"
        sim["t"] = 101.5  # the simulator moves on; no new data
        t_move = time.monotonic()
        time.sleep(1.5)
        moved = [a for t, a in tn.peer_items(peer, "diagnostics") if t > t_move + 0.3]
        st, _ = tn.diag_values(moved[-1], ": inputs")
        assert st.level == 2 and "camera" in st.message, (st.level, st.message)
        brakes = [c for t, c in tn.peer_items(peer, "control") if t > t_move and c.brake == 1.0]
        assert brakes, "brake once sim time passes the timeout"
    finally:
        sim["run"] = False
        tn.stop_node(node)
        peer.running = False
