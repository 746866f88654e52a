"""TF++'s driving command at the node, against an independent Cyclone DDS peer in its own network namespace: a model
with `use_discrete_command` subscribes to `~/command` (std_msgs/Int8, latched) and brakes until a command arrives;
an undefined road-option code is counted as malformed and changes nothing. The model's weights are a seeded random
init written by the PyTorch reference: this checks the node's inputs, not driving."""
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from safetensors.torch import save_file

import ros_peer as rp
from ros_peer import Stream, assert_only_brakes, controls, latest_diag, planned, wait_for

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from endfuser_torch import model as ref  # noqa: E402

pytestmark = pytest.mark.skipif(not rp.in_own_netns(), reason="DDS tests run only inside their own network namespace")


@pytest.fixture(scope="module")
def command_weights(tmp_path_factory):
    d = tmp_path_factory.mktemp("command_model")
    out = subprocess.run([str(rp.ROOT / "target" / "release" / "endfuser"), "config", "lite"], capture_output=True, text=True, check=True)
    cfg = yaml.safe_load(out.stdout)
    cfg["denoiser"]["use_discrete_command"] = True
    net = ref.EnDfuserRef(cfg).eval()
    ref.randomize_(net, 3)
    save_file({k: v.contiguous() for k, v in net.state_dict().items()}, d / "cmd.safetensors")
    (d / "cmd.yaml").write_text(yaml.safe_dump(cfg))
    return d / "cmd.safetensors"


def test_a_command_model_brakes_until_a_command_arrives_and_refuses_unknown_codes(tmp_path, command_weights):
    peer = rp.Peer(tmp_path)
    node, log = rp.start_node_ready(peer, "-p", f"weights:={command_weights}", "-p", "safety_rule:=false", "-p", "torch_threads:=1",
                                    "-p", "expected_rate_hz:=10.0")
    try:
        command = peer.writer("/endfuser/command", "std_msgs/msg/Int8", rp.reliable(1, latched=True))
        with Stream(peer) as s:
            time.sleep(3.0)
            t0 = time.monotonic() - 2.0
            before = controls(peer, t0)
            assert len(before) >= 20, "the control loop runs without a command"
            assert_only_brakes(before, "no command yet")
            assert not planned(s, before), "no plan without a command"
            status, values = latest_diag(peer, ": inputs")
            assert values["command"] == "none", values
            inf, _ = latest_diag(peer, ": inference")
            assert inf.level == 2 and "command" in inf.message, inf.message
            command.write(peer.msg("std_msgs/msg/Int8", data=1))
            wait_for(lambda: len(planned(s, controls(peer, time.monotonic() - 1.0))) >= 5, 10.0, "controls from plans once a command is latched")
            wait_for(lambda: latest_diag(peer, ": inputs")[1]["command"].startswith("left ("), 3.0, "the command in the diagnostics")
            command.write(peer.msg("std_msgs/msg/Int8", data=9))
            wait_for(lambda: int(latest_diag(peer, ": inputs")[1].get("malformed.command.unknown_code", 0)) == 1, 5.0, "the bad code counted")
            time.sleep(1.0)
            assert latest_diag(peer, ": inputs")[1]["command"].startswith("left ("), "a bad code changes nothing"
            assert len(planned(s, controls(peer, time.monotonic() - 1.0))) >= 5, "still driving from plans"
        assert node.poll() is None, "".join(log[-20:])
    finally:
        rp.stop_node(node)
        peer.running = False
