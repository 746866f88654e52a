"""The node's parameter services in rmw_cyclonedds's request/reply format: each request payload starts with a
header (the client's 64-bit id, a sequence number) that the reply repeats, and no related sample identity travels
with the sample. An independent client built here on Cyclone DDS (not ros2-client's mapping) gets, sets and is
refused as `ros2 param` on rmw_cyclonedds would be. The rmw_fastrtps format is test_fastdds.py's and ros2_param's."""
import dataclasses
import time
import types

import cyclonedds.idl.types as t
import pytest
from cyclonedds.idl import IdlStruct
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic

import ros_peer as rp

pytestmark = pytest.mark.skipif(not rp.in_own_netns(), reason="DDS tests run only inside their own network namespace")
CLIENT = 0x0123_4567_89AB_CDEF


def srv_type(peer, name, fields):
    """`rcl_interfaces::srv::dds_::<name>_` with rmw_cyclonedds's header members in front of `fields`."""
    ann = {"client_id": t.uint64, "seq": t.int64, **fields}
    cls = types.new_class(name, (IdlStruct,), {"typename": f"rcl_interfaces::srv::dds_::{name}_"}, lambda ns: ns.update({"__annotations__": ann}))
    return dataclasses.dataclass(cls)


class CycloneClient:
    def __init__(self, peer, service, req_fields, resp_fields):
        base = service.split("_")
        ty = "".join(w.capitalize() for w in base)
        self.Req = srv_type(peer, f"{ty}_Request", req_fields)
        self.Resp = srv_type(peer, f"{ty}_Response", resp_fields)
        self.w = DataWriter(peer.dp, Topic(peer.dp, f"rq/endfuser/{service}Request", self.Req), rp.reliable(10))
        self.r = DataReader(peer.dp, Topic(peer.dp, f"rr/endfuser/{service}Reply", self.Resp), rp.reliable(10))
        self.seq = 0

    def call(self, timeout=10.0, **kw):
        self.seq += 1
        deadline = time.monotonic() + timeout
        sent = 0.0
        while time.monotonic() < deadline:
            if time.monotonic() - sent > 1.0:  # until the server's reader has matched
                self.w.write(self.Req(client_id=CLIENT, seq=self.seq, **kw))
                sent = time.monotonic()
            for s in rp.valid(self.r.take(N=10)):
                if s.client_id == CLIENT and s.seq == self.seq:
                    return s
            time.sleep(0.02)
        raise AssertionError(f"no reply to request {self.seq}")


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
