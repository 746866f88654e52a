"""The node's parameter services in rmw_cyclonedds's request/reply format: each request payload starts with a
header (the client's 64-bit id, a sequence number) that the reply repeats, and no related sample identity travels
with the sample. An independent client built here on Cyclone DDS (not ros2-client's mapping) gets, sets and is
refused as `ros2 param` on rmw_cyclonedds would be. The rmw_fastrtps format is test_fastdds.py's and ros2_param's."""
import time

import cyclonedds.idl.types as t
import pytest

import ros_peer as rp
from ros_peer import CycloneClient

pytestmark = pytest.mark.skipif(not rp.in_own_netns(), reason="DDS tests run only inside their own network namespace")


def test_parameters_through_the_cyclonedds_request_format(tmp_path):
    peer = rp.Peer(tmp_path)
    T = peer.T
    node, log = rp.start_node_ready(peer, "-p", "init_random_preset:=lite", "-p", "torch_threads:=1")
    try:
        get = CycloneClient(peer, "get_parameters", {"names": t.sequence[str]}, {"values": t.sequence[T.get("rcl_interfaces/msg/ParameterValue")]})
        setp = CycloneClient(peer, "set_parameters", {"parameters": t.sequence[T.get("rcl_interfaces/msg/Parameter")]},
                             {"results": t.sequence[T.get("rcl_interfaces/msg/SetParametersResult")]})
        PV, Par = T.get("rcl_interfaces/msg/ParameterValue"), T.get("rcl_interfaces/msg/Parameter")
        value = lambda n: PV(type=2, bool_value=False, integer_value=n, double_value=0.0, string_value="", byte_array_value=b"", bool_array_value=[],  # noqa: E731
                             integer_array_value=[], double_array_value=[], string_array_value=[])
        before = get.call(names=["num_candidates", "ddim_steps"])
        ok = setp.call(parameters=[Par(name="num_candidates", value=value(64))])
        refused = setp.call(parameters=[Par(name="ddim_steps", value=value(0))])
        after = get.call(names=["num_candidates", "ddim_steps"])
        time.sleep(1.2)  # the next 1 Hz diagnostics come after every call
        diag = rp.latest_diag(peer, ": inputs")[1]
    finally:
        rp.stop_node(node)
        peer.running = False
    assert [v.integer_value for v in before.values] == [128, 2] and [v.type for v in before.values] == [2, 2]
    assert ok.results[0].successful, ok.results[0].reason
    assert not refused.results[0].successful and "ddim_steps" in refused.results[0].reason
    assert [v.integer_value for v in after.values] == [64, 2], "the valid set took, the refused one changed nothing"
    # Every request was understood: none counted as undecodable.
    assert int(diag.get("malformed_parameter_services", 0)) == 0, diag
