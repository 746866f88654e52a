"""Drive a managed node's lifecycle from rclpy the way nav2's lifecycle manager does: each transition named on the
command line in turn, the node's state after each; exit 1 at the first that fails. Run after
`source launch_scripts/ros_env.sh`, e.g. with the node started as `endfuser_node --ros-args -p autostart:=false`:

    python examples/lifecycle_manager.py /endfuser configure activate
    python examples/lifecycle_manager.py /endfuser deactivate cleanup shutdown
"""
import sys

import rclpy
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState

# Shutdown has one id per start state (5, 6, 7): asked by its label, the node picks the one that applies.
IDS = {"configure": Transition.TRANSITION_CONFIGURE, "cleanup": Transition.TRANSITION_CLEANUP,
       "activate": Transition.TRANSITION_ACTIVATE, "deactivate": Transition.TRANSITION_DEACTIVATE, "shutdown": 0}


def call(node, client, request, timeout=60.0):
    if not client.wait_for_service(timeout_sec=timeout):
        sys.exit(f"no {client.srv_name} service")
    future = client.call_async(request)
    rclpy.spin_until_future_complete(node, future, timeout_sec=timeout)
    if future.result() is None:
        sys.exit(f"{client.srv_name}: no reply within {timeout:.0f} s")
    return future.result()


def main():
    if len(sys.argv) < 3 or any(t not in IDS for t in sys.argv[2:]):
        sys.exit(f"usage: {sys.argv[0]} NODE {{{'|'.join(IDS)}}}...")
    target, transitions = sys.argv[1].rstrip("/"), sys.argv[2:]
    rclpy.init()
    node = rclpy.create_node("endfuser_lifecycle_manager")
    change = node.create_client(ChangeState, f"{target}/change_state")
    get = node.create_client(GetState, f"{target}/get_state")
    for name in transitions:
        request = ChangeState.Request()
        request.transition = Transition(id=IDS[name], label="shutdown" if name == "shutdown" else "")
        ok = call(node, change, request).success
        state = call(node, get, GetState.Request()).current_state.label
        print(f"{name}: {'ok' if ok else 'FAILED'}, now {state}", flush=True)
        if not ok:
            sys.exit(1)


if __name__ == "__main__":
    main()
