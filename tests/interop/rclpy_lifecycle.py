"""A lifecycle manager's walk over the node, as rclpy on rmw_fastrtps_cpp calls it: the steps given on the command
line in turn (a transition name, `state`, or `sleep:S`), each printed as one JSON line with its monotonic start and
end; then every ~/transition_event received, and the services and topics the graph shows for the node. Run by
test_lifecycle.py after `source launch_scripts/ros_env.sh`."""
import json
import sys
import time

import rclpy
from lifecycle_msgs.msg import Transition, TransitionEvent
from lifecycle_msgs.srv import ChangeState, GetAvailableTransitions, GetState

IDS = {"configure": Transition.TRANSITION_CONFIGURE, "cleanup": Transition.TRANSITION_CLEANUP,
       "activate": Transition.TRANSITION_ACTIVATE, "deactivate": Transition.TRANSITION_DEACTIVATE}


def reference_graph():
    """rclpy's own LifecycleNode (rcl_lifecycle's default machine), asked for its graph and states over its services."""
    from lifecycle_msgs.srv import GetAvailableStates
    from rclpy.lifecycle import LifecycleNode

    rclpy.init()
    ref = LifecycleNode("reference")
    asker = rclpy.create_node("reference_asker")
    out = {}
    for key, srv, name in [("graph", GetAvailableTransitions, "get_transition_graph"), ("available", GetAvailableTransitions, "get_available_transitions"),
                           ("states", GetAvailableStates, "get_available_states")]:
        c = asker.create_client(srv, f"/reference/{name}")
        assert c.wait_for_service(timeout_sec=30.0)
        future = c.call_async(srv.Request())
        while not future.done():
            rclpy.spin_once(ref, timeout_sec=0.01)
            rclpy.spin_once(asker, timeout_sec=0.01)
        r = future.result()
        out[key] = [[t.id, t.label] for t in r.available_states] if key == "states" else \
            [[t.transition.id, t.transition.label, t.start_state.id, t.goal_state.id] for t in r.available_transitions]
    print(json.dumps(out), flush=True)


def main():
    if sys.argv[1:] == ["--reference"]:
        return reference_graph()
    rclpy.init()
    node = rclpy.create_node("lifecycle_probe")
    events = []
    node.create_subscription(TransitionEvent, "/endfuser/transition_event",
                             lambda e: events.append([e.transition.id, e.start_state.id, e.goal_state.id, time.monotonic()]), 10)
    change = node.create_client(ChangeState, "/endfuser/change_state")
    get = node.create_client(GetState, "/endfuser/get_state")
    graph = node.create_client(GetAvailableTransitions, "/endfuser/get_transition_graph")
    available = node.create_client(GetAvailableTransitions, "/endfuser/get_available_transitions")

    def call(client, request):
        assert client.wait_for_service(timeout_sec=30.0), client.srv_name
        future = client.call_async(request)
        rclpy.spin_until_future_complete(node, future, timeout_sec=60.0)
        return future.result()

    for step in sys.argv[1:]:
        t0 = time.monotonic()
        out = {"step": step, "t0": t0}
        if step.startswith("sleep:"):
            end = t0 + float(step.split(":")[1])
            while time.monotonic() < end:
                rclpy.spin_once(node, timeout_sec=0.05)
        elif step == "state":
            out["state"] = call(get, GetState.Request()).current_state.label
        elif step == "available":
            out["available"] = [[t.transition.id, t.transition.label, t.start_state.id, t.goal_state.id]
                                for t in call(available, GetAvailableTransitions.Request()).available_transitions]
        elif step == "states":
            from lifecycle_msgs.srv import GetAvailableStates

            c = node.create_client(GetAvailableStates, "/endfuser/get_available_states")
            out["states"] = [[x.id, x.label] for x in call(c, GetAvailableStates.Request()).available_states]
        elif step == "graph":
            out["graph"] = [[t.transition.id, t.transition.label, t.start_state.id, t.goal_state.id]
                            for t in call(graph, GetAvailableTransitions.Request()).available_transitions]
        else:
            request = ChangeState.Request()
            request.transition = Transition(id=IDS.get(step, 0), label=step if step == "shutdown" else "")
            out["ok"] = call(change, request).success
        out["t1"] = time.monotonic()
        print(json.dumps(out), flush=True)
    end = time.monotonic() + 0.5
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
    services = {n: t for n, t in node.get_service_names_and_types() if n.startswith("/endfuser/")}
    topics = {n: t for n, t in node.get_topic_names_and_types() if n.startswith("/endfuser/")}
    print(json.dumps({"events": events, "services": services, "topics": topics}), flush=True)


if __name__ == "__main__":
    main()
