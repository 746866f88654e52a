"""The PyTorch trainer (endfuser_torch.train) against the Rust model and against itself: the same loss on the
same batch and noise, 2-process DDP equal to 1 process with the same global batch, a resumed run equal to an
uninterrupted one, and an export the Rust runtime reproduces."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import numpy as np
import torch
import yaml
from safetensors.torch import load_file, save_file

from endfuser_torch import model as ref
from rust_cli import preset

ROOT = Path(__file__).resolve().parents[2]
BIN = ROOT / "target" / "release" / "endfuser"
PY = sys.executable
torch.set_num_threads(2)




@pytest.mark.parametrize("m,command", [(1, False), (3, False), (3, True)])
def test_x0_loss_equals_the_rust_models(tmp_path, m, command):
    """`endfuser features` evaluates the x0 loss of Eq. 3 (`EnDfuser::diffusion_loss`) on given labels, steps and
    noises; the PyTorch loss on the same weights and inputs must agree (also for a model that reads the command)."""
    cfg = preset("lite")
    cfg["denoiser"]["use_discrete_command"] = command
    net = ref.EnDfuserRef(cfg).eval()
    ref.randomize_(net, 11)
    save_file({k: v.contiguous() for k, v in net.state_dict().items()}, tmp_path / "m.safetensors")
    (tmp_path / "m.yaml").write_text(yaml.safe_dump(cfg))
    g = torch.Generator().manual_seed(5)
    b = 3
    h, w = cfg["backbone"]["image_size"]
    x = {"image": torch.rand(b, 3, h, w, generator=g) * 255, "lidar": torch.randint(0, 6, (b, 1, 256, 256), generator=g).float() / 5,
         "target_point": torch.randn(b, 2, generator=g) * 10, "speed": torch.rand(b, 1, generator=g) * 8,
         "waypoints": torch.cumsum(torch.rand(b, 8, 2, generator=g), 1) * 2,
         # steps across the whole schedule, the ends included
         "k": torch.tensor([0, 57, cfg["diffusion"]["train_steps"] - 1]), "eps": torch.randn(b * m, 8, 2, generator=g),
         "command": ref.command_one_hot([1, 3, 2])}
    save_file(x, tmp_path / "in.safetensors")
    subprocess.run([str(BIN), "features", "--weights", str(tmp_path / "m.safetensors"), "--inputs", str(tmp_path / "in.safetensors"),
                    "--output", str(tmp_path / "out.safetensors")], check=True, capture_output=True)
    rust = load_file(tmp_path / "out.safetensors")["x0_loss"].item()
    with torch.no_grad():
        mem = net.encode(x["image"], x["lidar"], x["target_point"], x["speed"], x["command"])
        torch_loss = ref.x0_loss(net, mem, x["waypoints"], x["k"], x["eps"]).item()
        # The tolerance discriminates: another noise draw moves the loss by far more than it allows.
        other = ref.x0_loss(net, mem, x["waypoints"], x["k"], torch.randn(b * m, 8, 2, generator=g)).item()
    print(f"m={m}: Rust {rust:.7f}, PyTorch {torch_loss:.7f}, relative difference {abs(rust - torch_loss) / rust:.1e}")
    assert abs(rust - torch_loss) <= 1e-5 * rust
    assert abs(other - torch_loss) > 10 * 1e-5 * torch_loss


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    """Two 14 s expert routes in one town (about 37 training and 37 validation frames), camera-shift copies included."""
    d = tmp_path_factory.mktemp("data")
    subprocess.run([str(BIN), "sim", "collect", "--out", str(d), "--routes", "2", "--towns", "1", "--seconds", "14", "--jobs", "1"],
                   check=True, capture_output=True)
    return d


def train(data, out, *extra, procs=1, wait=True):
    """endfuser_torch.train on the tiny set: batch 4 (global), 1 thread and no loader workers per process, a cheap
    validation; `procs` > 1 runs it under torchrun (gloo on the loopback)."""
    args = ["-m", "endfuser_torch.train", "--data", str(data), "--all-routes", "--out", str(out), "--batch-size", "4", "--workers", "0",
            "--threads", "1", "--val-frames", "4", "--val-candidates", "8", "--no-export", *map(str, extra)]
    cmd = [PY, *args] if procs == 1 else [str(Path(PY).parent / "torchrun"), "--standalone", f"--nproc_per_node={procs}", *args]
    env = {**os.environ, "GLOO_SOCKET_IFNAME": "lo", "OMP_NUM_THREADS": "1"}
    if not wait:
        return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    return torch.load(out / "checkpoint.pt", weights_only=True)


def weights_distance(a, b):
    ks = [k for k in a if a[k].is_floating_point() and "running_" not in k]
    return sum(((a[k] - b[k]).double() ** 2).sum() for k in ks).sqrt().item()


def test_two_process_ddp_equals_one_process_with_the_same_global_batch(tiny_data, tmp_path):
    from endfuser_torch import train as T

    one = train(tiny_data, tmp_path / "one", "--max-steps", 3)
    two = train(tiny_data, tmp_path / "two", "--max-steps", 3, procs=2)
    # A control that must differ: one process, another global batch (2 frames).
    other = train(tiny_data, tmp_path / "other", "--max-steps", 3, "--batch-size", 2)
    assert one["step"] == two["step"] == other["step"] == 3
    w0 = T.init_model(yaml.safe_load((tmp_path / "one" / "config.yaml").read_text()), 0).state_dict()
    moved = weights_distance(one["model"], w0)
    ddp = weights_distance(two["model"], one["model"]) / moved
    control = weights_distance(other["model"], one["model"]) / moved
    print(f"after 3 steps: |w_2proc − w_1proc| = {ddp:.1e} and |w_batch2 − w_1proc| = {control:.2f} of |w_1proc − w_init| ({moved:.3f})")
    # Adam turns float noise in gradients that are zero analytically (attention key biases) into full-size steps,
    # so the comparison is over all the weights, not per element.
    assert ddp < 1e-2
    assert control > 0.1


def test_the_loss_balance_by_hand():
    """Hand-computed: the EMA of both losses, their ratio, and no weight for a zero or broken auxiliary loss."""
    from endfuser_torch.train import LossBalance

    b = LossBalance(0.5)
    assert abs(b.weight(0.02, 1.0) - 0.01) < 1e-15
    assert abs(b.weight(0.01, 0.5) - 0.01) < 1e-15
    assert abs(b.ema[0] - 0.0198) < 1e-15 and abs(b.ema[1] - 0.99) < 1e-15
    b = LossBalance(0.5)
    for _ in range(2000):
        w = b.weight(0.004, 0.8)
    assert abs(w * 0.8 - 0.5 * 0.004) < 1e-12
    assert LossBalance(0.5).weight(0.01, 0.0) == 0.0


def test_a_resumed_run_continues_the_killed_one_step_for_step(tiny_data, tmp_path):
    # 12 steps cross the end of the first epoch (9 steps of 4 frames) and its validation. With the BEV head and its
    # balanced weight, whose moving averages must resume too.
    extra = ("--max-steps", 12, "--epochs", 2, "--checkpoint-every", 4, "--preset", "lite_bev", "--bev-semantic-balance", 0.5)
    whole = train(tiny_data, tmp_path / "whole", *extra)
    assert whole["bev_balance_ema"] is not None
    out = tmp_path / "killed"
    p = train(tiny_data, out, *extra, wait=False)
    ck = out / "checkpoint.pt"
    deadline = time.time() + 300
    while time.time() < deadline and p.poll() is None:
        if ck.exists() and torch.load(ck, weights_only=True)["step"] >= 4:
            break
        time.sleep(0.05)
    assert p.poll() is None, "the run ended before it could be killed: " + p.stderr.read().decode()[-2000:]
    p.send_signal(signal.SIGKILL)
    p.wait()
    killed_at = torch.load(ck, weights_only=True)["step"]
    assert 4 <= killed_at < 12
    resumed = train(tiny_data, out, *extra, "--resume")
    assert resumed["bev_balance_ema"] == whole["bev_balance_ema"]
    assert resumed["step"] == whole["step"] == 12 and resumed["epoch"] == whole["epoch"] == 1
    diff = max((resumed["model"][k].double() - whole["model"][k].double()).abs().max().item() for k in whole["model"] if whole["model"][k].is_floating_point())
    print(f"killed after step {killed_at}, resumed to 12: max |Δw| = {diff:.1e}")
    assert diff == 0.0
    for k in ("exp_avg", "exp_avg_sq", "max_exp_avg_sq"):
        assert all(torch.equal(resumed["optimizer"]["state"][i][k], s[k]) for i, s in whole["optimizer"]["state"].items())
    # The metrics log holds each step once: rows after the checkpoint were dropped and logged again.
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    want = [json.loads(line) for line in (tmp_path / "whole" / "metrics.jsonl").read_text().splitlines()]
    assert [(r["kind"], r["step"]) for r in rows] == [(r["kind"], r["step"]) for r in want]
    assert [r.get("loss") for r in rows] == [r.get("loss") for r in want]


def test_a_frozen_converted_backbone_stays_as_loaded_and_bf16_trains(tiny_data, tmp_path):
    """--init-backbone + --freeze-backbone (the cheap way to tfpp weights: train only the planning part on a converted
    TF++ backbone), here with a lite backbone in TF++ names, under bf16 autocast, for a model that reads the driving
    command (the paper's TF++ has it)."""
    shipped = load_file(ROOT / "weights" / "lite.safetensors")
    backbone = {k[len("backbone."):]: v for k, v in shipped.items() if k.startswith("backbone.")}
    save_file(backbone, tmp_path / "backbone.safetensors")
    c = train(tiny_data, tmp_path / "frozen", "--max-steps", 3, "--init-backbone", tmp_path / "backbone.safetensors", "--freeze-backbone", "--bf16",
              "--discrete-command")
    w = c["model"]
    assert w["cond.speed_mlp.0.weight"].shape[1] == 7, "speed and the 6-way command one-hot"
    assert all(torch.equal(w["backbone." + k], v) for k, v in backbone.items()), "a frozen backbone does not move"
    from endfuser_torch import train as T

    w0 = T.init_model(yaml.safe_load((tmp_path / "frozen" / "config.yaml").read_text()), 0).state_dict()
    planning = [k for k in w if not k.startswith("backbone.") and w[k].is_floating_point()]
    assert all(not torch.equal(w[k], w0[k]) for k in planning if k.endswith("weight")), "the planning part trains"
    # AdamW holds state for the trainable (planning) weights only.
    assert len(c["optimizer"]["state"]) == sum(1 for k in planning if "running_" not in k)


def test_the_export_is_gated_by_the_rust_runtime(tmp_path):
    """endfuser_torch.export writes safetensors + sidecar only if `endfuser features` on them reproduces the PyTorch
    memory and candidates; a sidecar that describes another network (here: one without the command input) is
    refused and both files are removed."""
    from endfuser_torch import export as E

    cfg = preset("lite")
    cfg["denoiser"]["use_discrete_command"] = True
    net = ref.EnDfuserRef(cfg).eval()
    ref.randomize_(net, 12)
    errs = E.export(net, cfg, tmp_path / "ok.safetensors")
    assert (tmp_path / "ok.safetensors").exists() and (tmp_path / "ok.yaml").exists()
    assert errs and max(errs.values()) <= E.RTOL
    wrong = {**cfg, "denoiser": {**cfg["denoiser"], "use_discrete_command": False}}
    with pytest.raises(E.ParityError, match="cannot load"):
        E.export(net, wrong, tmp_path / "bad.safetensors")
    assert not (tmp_path / "bad.safetensors").exists() and not (tmp_path / "bad.yaml").exists()


def test_turn_frames_and_the_oversampled_epoch_plan_by_hand():
    """--oversample-turns: the turning frames by bearing (CARLA ego frame, y right), the plan holds every frame once
    plus each turning frame `copies` more times, and without extras the plan is the plain permutation."""
    from endfuser_torch import train as T

    # Bearings: 0°, 45° right, 29.7° left (atan(0.57)), 30.3° left (atan(0.585)), 120° left (behind), 90° right.
    tp = np.array([[20.0, 0.0], [10.0, 10.0], [10.0, -5.7], [10.0, -5.85], [-5.0, -8.66], [0.0, 3.0]])
    assert T.turn_frames(tp, 30.0).tolist() == [1, 3, 4, 5]
    assert T.turn_frames(tp, 50.0).tolist() == [4, 5]
    plain = T.epoch_plan(0, 2, 6, False, 0.0, 3)
    assert sorted(plain.flatten().tolist()) == list(range(6))
    assert torch.equal(plain, T.epoch_plan(0, 2, 6, False, 0.0, 3, np.array([], np.int64))), "no extras: the plain plan"
    extra = np.tile(T.turn_frames(tp, 30.0), 2)
    plan = T.epoch_plan(0, 2, 6, False, 0.0, 2, extra)
    assert plan.shape == (7, 2)
    assert np.bincount(plan.flatten().numpy(), minlength=6).tolist() == [1, 3, 1, 3, 3, 3]
    # With twins, an item is its frame or the frame's twin (index + 6), never anything else.
    twin_plan = T.epoch_plan(0, 2, 6, True, 0.5, 2, extra).flatten().numpy()
    assert np.bincount(twin_plan % 6, minlength=6).tolist() == [1, 3, 1, 3, 3, 3] and twin_plan.max() < 12 and (twin_plan >= 6).any()


def test_init_fine_tunes_given_weights_with_their_sidecar(tiny_data, tmp_path):
    """--init: the model starts from the given weights (its config from the .yaml beside them) and moves from there;
    at learning rate 0 nothing moves; --init together with --init-backbone is refused."""
    from endfuser_torch import train as T

    shipped = ROOT / "weights" / "lite.safetensors"
    start = load_file(shipped)
    still = train(tiny_data, tmp_path / "still", "--init", shipped, "--max-steps", 1, "--lr", 0)
    assert all(torch.equal(still["model"][k], v) for k, v in start.items()), "at lr 0 the loaded weights stay"
    moved = train(tiny_data, tmp_path / "ft", "--init", shipped, "--max-steps", 3, "--lr-milestones", 0)
    cfg = yaml.safe_load(shipped.with_suffix(".yaml").read_text())
    assert yaml.safe_load((tmp_path / "ft" / "config.yaml").read_text()) == cfg
    d = weights_distance(moved["model"], start)
    fresh = weights_distance(start, T.init_model(cfg, 0).state_dict())
    print(f"3 fine-tune steps at 3e-5 moved the weights {d:.3f}; an untrained model is {fresh:.1f} away")
    assert 0 < d < 0.01 * fresh
    r = subprocess.run([PY, "-m", "endfuser_torch.train", "--data", str(tiny_data), "--out", str(tmp_path / "bad"), "--init", str(shipped),
                        "--init-backbone", str(shipped)], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode != 0 and "--init-backbone" in r.stderr


def test_bev_semantic_setups_that_cannot_train_are_refused(tiny_data, tmp_path):
    """A BEV loss on a model without the head, both BEV weightings at once, and BEV labels missing from the data
    are errors that say so, not silent no-ops."""
    def fails(out, *extra, data=tiny_data):
        r = subprocess.run([PY, "-m", "endfuser_torch.train", "--data", str(data), "--all-routes", "--out", str(tmp_path / out), "--workers", "0",
                            "--threads", "1", "--max-steps", "1", "--no-export", *map(str, extra)], cwd=ROOT, capture_output=True, text=True)
        assert r.returncode != 0, r.stderr[-2000:]
        return r.stderr
    assert "no BEV semantic head" in fails("a", "--preset", "lite", "--bev-semantic-weight", 0.1)
    assert "both given" in fails("b", "--preset", "lite_bev", "--bev-semantic-weight", 0.1, "--bev-semantic-balance", 0.5)
    import shutil

    bare = tmp_path / "bare"
    shutil.copytree(tiny_data, bare)
    for d in bare.rglob("bev_semantics"):
        shutil.rmtree(d)
    assert "bev_semantics" in fails("c", "--preset", "lite_bev", "--bev-semantic-weight", 0.1, data=bare)
