"""use_sim_time: outputs are stamped with /clock; input ages stay monotonic, and the /clock stream is an input of
its own. A /clock that stops, jumps back, or cannot be decoded brakes the node, and the clock task lives on: when
/clock and the inputs come back, so does control. Runs in its own network namespace, like test_node.py."""
import threading
import time

import pytest
from cyclonedds.domain import DomainParticipant

import ros_peer as rp
from ros_peer import Stream, assert_only_brakes, controls, is_brake, key, latest_diag, planned, wait_for

pytestmark = pytest.mark.skipif(not rp.in_own_netns(), reason="DDS tests run only inside their own network namespace")

INPUT_TIMEOUT = 0.5


class SimClock:
    """/clock at 50 Hz from a thread; `run` false stops it, `t` can be set to jump."""

    def __init__(self, peer):
        self.w = peer.writer("/clock", "rosgraph_msgs/msg/Clock", rp.best_effort(1))
        self.peer, self.t, self.run, self.alive = peer, 100.0, True, True
        threading.Thread(target=self._loop, daemon=True).start()

    def _loop(self):
        while self.alive:
            if self.run:
                ns = int(self.t * 1e9)
                self.w.write(self.peer.msg("rosgraph_msgs/msg/Clock", clock=self.peer.msg("builtin_interfaces/msg/Time", sec=ns // 10**9, nanosec=ns % 10**9)))
                self.t += 0.02
            time.sleep(0.02)


def test_clock_faults_brake_and_the_clock_task_survives(tmp_path):
    peer = rp.Peer(tmp_path)
    clock = SimClock(peer)
    node, log = rp.start_node("-p", "init_random_preset:=lite", "-p", "use_sim_time:=true", "-p", "torch_threads:=1", "-p", "safety_rule:=false")
    # A Clock type name with a one-byte layout, from its own participant: undecodable as rosgraph_msgs/Clock.
    rogue = DomainParticipant(0)
    Short = rp.undecodable_type("rosgraph_msgs::msg::dds_::Clock_")
    garbage = rp.dds_writer(rogue, "/clock", Short, rp.best_effort(1))
    try:
        wait_for(lambda: peer.take("diagnostics"), 30, "diagnostics")
        with Stream(peer) as s:
            time.sleep(2.5)
            assert planned(s, controls(peer, time.monotonic() - 1.0)), "driving under sim time:\n" + "".join(log[-20:])
            st = rp.diag_values(peer.take("diagnostics")[-1], ": inference")[0]
            ns = peer.take("diagnostics")[-1].header.stamp
            assert abs(ns.sec + ns.nanosec * 1e-9 - clock.t) < 2.0, "diagnostics are stamped with sim time"

            # 1. /clock stops while every sensor keeps coming.
            clock.run = False
            t_stop = time.monotonic()
            time.sleep(1.5)
            gate = [(tt, c) for tt, c in controls(peer, t_stop) if is_brake(c) and (tt, c) not in planned(s, controls(peer, t_stop))]
            assert gate, "brake when /clock stops"
            first = gate[0][0]
            assert first - t_stop <= INPUT_TIMEOUT + 0.05 + 0.3, f"first brake {first - t_stop:.3f} s after /clock stopped"
            # Until the timeout a plan may still drive (a tick can brake for a slow frame first, on a loaded
            # machine); from one control period after it, only brakes.
            assert_only_brakes(controls(peer, max(first, t_stop + INPUT_TIMEOUT + 0.1), t_stop + 1.5), "clock stopped")
            # The first diagnostics computed after the brake: the newest one may predate it.
            st, vals = rp.next_diag(peer, ": inputs", first + 0.05)
            assert st.level == 2 and "clock" in st.message, (st.level, st.message)
            clock.run = True
            time.sleep(1.5)
            assert planned(s, controls(peer, time.monotonic() - 0.8)), "control resumes with /clock"

            # 2. /clock jumps back 10 s: everything received before is stale, and so is the plan made on it.
            back0 = int(latest_diag(peer, ": inputs")[1].get("malformed.clock.backwards", 0))
            i_jump = len(s.sent)
            clock.t -= 10.0
            t_jump = time.monotonic()
            time.sleep(1.5)
            gate = [tt for tt, c in controls(peer, t_jump) if is_brake(c) and key(c.header.stamp) not in {k for _, k in s.sent}]
            assert gate and gate[0] - t_jump <= 0.05 + 0.1, "brake at once when /clock goes back"
            index = {k: i for i, (_, k) in enumerate(s.sent)}
            old = [c for tt, c in controls(peer, gate[0]) if index.get(key(c.header.stamp), len(s.sent)) < i_jump - 2]
            assert not old, f"{len(old)} plans on pre-jump inputs drove after the jump"
            assert planned(s, controls(peer, t_jump + 0.8)), "control resumes on inputs after the jump"
            assert int(rp.next_diag(peer, ": inputs", gate[0] + 0.05)[1]["malformed.clock.backwards"]) == back0 + 1

            # 3. An undecodable /clock message: counted, a brake, and the clock task lives on.
            und0 = int(latest_diag(peer, ": inputs")[1].get("malformed.clock.undecodable", 0))
            garbage.write(Short(b=1))
            t_bad = time.monotonic()
            time.sleep(1.5)
            stamps = {k for _, k in s.sent}
            assert [c for tt, c in controls(peer, t_bad, t_bad + 0.3) if is_brake(c) and key(c.header.stamp) not in stamps], "brake on an undecodable /clock"
            assert int(rp.next_diag(peer, ": inputs", t_bad + 0.1)[1]["malformed.clock.undecodable"]) == und0 + 1
            assert planned(s, controls(peer, t_bad + 0.8)), "the clock task survived: control resumes"
        assert node.poll() is None, "".join(log[-20:])
    finally:
        clock.alive = False
        rp.stop_node(node)
        peer.running = False
