"""The node as a managed (lifecycle) node. rclpy on rmw_fastrtps_cpp drives it as nav2's lifecycle manager does
(configure, activate, deactivate, activate, shutdown), while the Cyclone peer of tools/ros_peer.py feeds it sensors
and watches the control, the candidates and the diagnostics; the transition graph is compared with rclpy's own
LifecycleNode's. Then the rmw_cyclonedds request format, a failed configure, the autostart default, and SIGINT in
each state. Runs in its own network namespace, like test_node.py."""
import json
import os
import subprocess
import time

import cyclonedds.idl.types as t
import pytest

import ros_peer as rp
from ros_peer import CycloneClient, Stream, assert_only_brakes, controls, is_brake, planned, wait_for

pytestmark = pytest.mark.skipif(not rp.in_own_netns(), reason="DDS tests run only inside their own network namespace")
ROS_ENV = rp.ROOT / "launch_scripts" / "ros_env.sh"
PROBE = rp.ROOT / "tests" / "interop" / "rclpy_lifecycle.py"
LITE = f"weights:={rp.ROOT / 'weights' / 'lite.safetensors'}"
GRACE = 0.5  # the node's final-brake window
ENV = {**os.environ, **{k: v for k, v in rp.NODE_ENV.items() if v is not None}}  # loopback-only discovery


def rclpy_probe(*steps, timeout=180):
    """Run the rclpy lifecycle probe with `steps`; its step records and its final record (events, graph names)."""
    r = subprocess.run(["bash", "-c", f'source "{ROS_ENV}" && exec python "{PROBE}" {" ".join(steps)}'], capture_output=True, text=True, timeout=timeout, env=ENV)
    assert r.returncode == 0, f"{r.stdout}\n{r.stderr}"
    rows = [json.loads(line) for line in r.stdout.splitlines() if line.startswith("{")]
    return rows[:-1], rows[-1]


def diag_at(peer, suffix, t0, t1):
    """Every (status, values) of `suffix` received within [t0, t1]."""
    return [rp.diag_values(d, suffix) for tt, d in peer.items("diagnostics") if t0 <= tt <= t1]


def test_a_lifecycle_manager_walks_the_node_through_its_states(tmp_path):
    peer = rp.Peer(tmp_path)
    node, log = rp.start_node_ready(peer, "-p", LITE, "-p", "torch_threads:=1", "-p", "autostart:=false")
    try:
        with Stream(peer, hz=10.0) as s:
            t_start = time.monotonic()
            steps, final = rclpy_probe("state", "available", "graph", "states", "sleep:1.5", "configure", "state", "sleep:1.5", "activate", "sleep:2.5",
                                       "deactivate", "state", "sleep:2", "activate", "sleep:2.5", "shutdown", "state", "available", "sleep:1.5")
            t_end = time.monotonic()
            alive = node.poll() is None
            time.sleep(1.2)
        code = rp.stop_node(node)
    finally:
        peer.running = False
    by = {}
    for r in steps:
        by.setdefault(r["step"], []).append(r)
    _, reference = rclpy_probe("--reference")
    # rcl_lifecycle's interface, equal to rclpy's own LifecycleNode's.
    assert by["graph"][0]["graph"] == reference["graph"]
    assert by["states"][0]["states"] == reference["states"]
    assert by["available"][0]["available"] == reference["available"], "unconfigured: configure and shutdown"
    assert by["available"][1]["available"] == [], "finalized: nothing"
    for name, ty in [("change_state", "ChangeState"), ("get_state", "GetState"), ("get_available_states", "GetAvailableStates"),
                     ("get_available_transitions", "GetAvailableTransitions"), ("get_transition_graph", "GetAvailableTransitions")]:
        assert final["services"].get(f"/endfuser/{name}") == [f"lifecycle_msgs/srv/{ty}"], final["services"]
    assert final["topics"].get("/endfuser/transition_event") == ["lifecycle_msgs/msg/TransitionEvent"]

    assert [r["state"] for r in by["state"]] == ["unconfigured", "inactive", "inactive", "finalized"]
    assert all(r["ok"] for k in ("configure", "activate", "deactivate", "shutdown") for r in by[k])
    # Two events per transition: into the transition state, then out of it.
    assert [e[1:3] for e in final["events"]] == [[1, 10], [10, 2], [2, 13], [13, 3], [3, 14], [14, 2], [2, 13], [13, 3], [3, 12], [12, 4]]
    assert [e[0] for e in final["events"]] == [1, 10, 3, 30, 4, 40, 3, 30, 7, 50]

    conf, act1, deact, act2, shut = by["configure"][0], by["activate"][0], by["deactivate"][0], by["activate"][1], by["shutdown"][0]
    # Unconfigured and inactive before the first activation: no control at all, no candidates; the diagnostics say why.
    assert not controls(peer, t_start, act1["t0"]), "no control before the first activate"
    assert not peer.take("candidates", t_start) or min(tt for tt, _ in peer.items("candidates")) >= act1["t0"]
    unconf = diag_at(peer, ": inference", t_start, conf["t0"])
    assert unconf and all(st.level == 1 and v["lifecycle_state"] == "unconfigured" for st, v in unconf), [(st.level, st.message) for st, _ in unconf]
    inactive = diag_at(peer, ": inference", conf["t1"] + 0.1, act1["t0"])
    assert inactive and all(v["lifecycle_state"] == "inactive" for _, v in inactive)
    # Active: plans drive, the diagnostics say active.
    assert planned(s, controls(peer, act1["t1"] + 1.0, deact["t0"])), "plans reach the control once active:\n" + "".join(log[-20:])
    active = diag_at(peer, ": inference", act1["t1"] + 1.2, deact["t0"])
    assert active and all(v["lifecycle_state"] == "active" and "not planning" not in st.message for st, v in active), [st.message for st, _ in active]
    # Deactivate: a brake at once, brakes only, then silence; no fresh plan or candidate set.
    after = controls(peer, deact["t0"], act2["t0"])
    assert after and is_brake(after[-1][1]), "the last control after deactivate is a brake"
    assert_only_brakes([(tt, c) for tt, c in after if tt >= deact["t1"]], "inactive")
    assert not controls(peer, deact["t1"] + GRACE + 0.3, act2["t0"]), "inactive: the control goes silent after the final brake"
    assert not peer.take("candidates", deact["t1"] + 0.3) or all(tt >= act2["t0"] for tt, _ in peer.items("candidates") if tt >= deact["t1"] + 0.3)
    # Activate again: plans resume, and none of them from before the deactivation.
    again = controls(peer, act2["t1"] + 1.0, shut["t0"])
    assert planned(s, again), "plans resume after the second activate"
    # Shutdown from active: brakes, then nothing; the process lives on, finalized, until SIGINT, and exits 0.
    last = controls(peer, shut["t0"], t_end + 1.2)
    assert last and all(is_brake(c) for tt, c in last if tt >= shut["t1"]) and is_brake(last[-1][1])
    assert not controls(peer, shut["t1"] + GRACE + 0.3, t_end + 1.2), "finalized: no control"
    assert alive and code == 0, "".join(log[-20:])


def test_a_failed_configure_keeps_the_node_unconfigured_and_says_why(tmp_path):
    """A weights file that does not exist: configure fails with the reason in /rosout (the node's log) and the
    diagnostics; the node lives on, unconfigured. `weights` may change while not active, and the next configure
    takes it; while active it is refused. rmw_cyclonedds's request format throughout."""
    peer = rp.Peer(tmp_path)
    T = peer.T
    missing = tmp_path / "missing.safetensors"
    node, log = rp.start_node_ready(peer, "-p", f"weights:={missing}", "-p", "torch_threads:=1", "-p", "autostart:=false", env={"RUST_LOG": None})
    try:
        Tr, St = T.get("lifecycle_msgs/msg/Transition"), T.get("lifecycle_msgs/msg/State")
        change = CycloneClient(peer, "change_state", {"transition": Tr}, {"success": t.uint8}, pkg="lifecycle_msgs")
        get = CycloneClient(peer, "get_state", {}, {"current_state": St}, pkg="lifecycle_msgs")
        setp = CycloneClient(peer, "set_parameters", {"parameters": t.sequence[T.get("rcl_interfaces/msg/Parameter")]},
                             {"results": t.sequence[T.get("rcl_interfaces/msg/SetParametersResult")]})
        PV, Par = T.get("rcl_interfaces/msg/ParameterValue"), T.get("rcl_interfaces/msg/Parameter")
        text = lambda v: PV(type=4, bool_value=False, integer_value=0, double_value=0.0, string_value=v, byte_array_value=b"", bool_array_value=[],  # noqa: E731
                            integer_array_value=[], double_array_value=[], string_array_value=[])
        assert get.call(structure_needs_at_least_one_member=0).current_state.label == "unconfigured"
        failed = change.call(timeout=60, resend=False, transition=Tr(id=1, label=""))
        state = get.call(structure_needs_at_least_one_member=0).current_state
        t_fail = time.monotonic()
        st, v = rp.next_diag(peer, ": inference", t_fail + 0.05)
        alive = node.poll() is None
        # Not while unconfigured only: a good file set now is what the next configure loads.
        took = setp.call(parameters=[Par(name="weights", value=text(str(rp.ROOT / "weights" / "lite.safetensors")))])
        configured = change.call(timeout=60, resend=False, transition=Tr(id=0, label="configure"))
        activated = change.call(timeout=60, resend=False, transition=Tr(id=3, label=""))
        refused = setp.call(parameters=[Par(name="weights", value=text(str(missing)))])
        active = get.call(structure_needs_at_least_one_member=0).current_state.label
    finally:
        rp.stop_node(node)
        peer.running = False
    assert not failed.success and state.label == "unconfigured" and alive
    assert st.level == 2 and "missing.safetensors" in v["lifecycle_last_failure"] and "configure" in st.message, (st.level, st.message, v)
    assert any("configure failed" in line and "missing.safetensors" in line for line in log), "".join(log[-20:])
    assert took.results[0].successful, took.results[0].reason
    assert configured.success and activated.success and active == "active", "".join(log[-20:])
    assert not refused.results[0].successful and "active" in refused.results[0].reason


def test_autostart_is_active_and_deactivate_stops_the_plans(tmp_path):
    """The default: the node comes up active; deactivate gives inactive, no fresh plan and a braking control;
    activate resumes the plans (the examples/lifecycle_manager.py a user runs)."""
    peer = rp.Peer(tmp_path)
    node, log = rp.start_node_ready(peer, "-p", LITE, "-p", "torch_threads:=1")
    example = rp.ROOT / "examples" / "lifecycle_manager.py"
    run = lambda *a: subprocess.run(["bash", "-c", f'source "{ROS_ENV}" && exec python "{example}" /endfuser {" ".join(a)}'], capture_output=True, text=True, timeout=120, env=ENV)  # noqa: E731
    try:
        with Stream(peer, hz=10.0) as s:
            steps, _ = rclpy_probe("state", "sleep:1.5")
            wait_for(lambda: planned(s, controls(peer, time.monotonic() - 0.5)), 20, "plans under autostart")
            t_d = time.monotonic()
            down = run("deactivate")
            t_d1 = time.monotonic()
            time.sleep(1.5)
            t_a = time.monotonic()
            up = run("activate")
            wait_for(lambda: planned(s, controls(peer, t_a)), 20, "plans after activate")
    finally:
        rp.stop_node(node)
        peer.running = False
    assert steps[0]["state"] == "active"
    assert down.returncode == 0 and down.stdout.strip() == "deactivate: ok, now inactive", down.stdout + down.stderr
    assert up.returncode == 0 and up.stdout.strip() == "activate: ok, now active", up.stdout + up.stderr
    between = controls(peer, t_d1, t_a)
    assert between and all(is_brake(c) for _, c in between), "inactive: brakes, then nothing"
    assert not [1 for tt, _ in peer.items("candidates") if t_d1 + 0.3 <= tt <= t_a], "no fresh plan while inactive"


@pytest.mark.parametrize("autostart,steps,state", [("false", [], "unconfigured"), ("false", ["configure"], "inactive"), ("true", [], "active")])
def test_sigint_brakes_and_exits_in_every_state(tmp_path, autostart, steps, state):
    peer = rp.Peer(tmp_path)
    node, log = rp.start_node_ready(peer, "-p", LITE, "-p", "torch_threads:=1", "-p", f"autostart:={autostart}")
    try:
        with Stream(peer, hz=10.0):
            rows, _ = rclpy_probe(*steps, "state", "sleep:1")
            t_sig = time.monotonic()
            code = rp.stop_node(node)
            time.sleep(0.3)
    finally:
        peer.running = False
    assert rows[-2]["state"] == state
    # A plan published as the signal came can still arrive just after it; from 0.1 s on, only brakes.
    after = controls(peer, t_sig + 0.1)
    assert code == 0, "".join(log[-20:])
    assert after and all(is_brake(c) for _, c in after), f"{state}: {len(after)} controls after SIGINT, all brakes"
