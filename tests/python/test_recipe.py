"""endfuser_torch.recipe's bookkeeping, by hand: which stages a run still needs, the resume flag of a stopped
training, and a --save-to / --restore-from round trip (what a session on a fresh machine starts from)."""
import argparse
from pathlib import Path

from endfuser_torch import recipe as R


def touch(p: Path, text="x"):
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(text)


def test_only_what_an_unfinished_stage_needs_runs(tmp_path):
    stages = R.stages([0])
    assert [s.name for s in R.to_run(stages, tmp_path, None)] == [s.name for s in stages], "nothing done: everything"
    # A finished base model: its data is not collected again; ft2 still needs base, wide_lamps and dagger (-> turns).
    touch(tmp_path / "base" / "final.safetensors")
    assert [s.name for s in R.to_run(stages, tmp_path, "ft2")] == ["wide_heads", "wide_lamps", "turns", "dagger", "ft1", "ft2"]
    assert [s.name for s in R.to_run(stages, tmp_path, "base")] == []
    touch(tmp_path / "ft2" / "final.safetensors")
    assert [s.name for s in R.to_run(stages, tmp_path, None)] == ["eval_test_seed0"]


def test_a_stopped_training_resumes_and_the_commands_are_the_recipes(tmp_path):
    by = {s.name: s for s in R.stages([0, 1])}
    a = argparse.Namespace(procs=2, workers=2, threads=1, device="cpu")
    cmd = R.command(by["turns"], tmp_path, a)
    assert "torchrun" in cmd[0] and "--resume" not in cmd
    assert cmd[cmd.index("--init") + 1] == str(tmp_path / "base" / "final.safetensors")
    assert cmd[cmd.index("--oversample-turns") + 1] == "2" and cmd[cmd.index("--lr-milestones") + 1] == "2"
    touch(tmp_path / "turns" / "checkpoint.pt")
    assert "--resume" in R.command(by["turns"], tmp_path, a)
    ft1 = R.command(by["ft1"], tmp_path, argparse.Namespace(procs=1, workers=0, threads=0, device="cuda"))
    assert ft1[1:3] == ["-m", "endfuser_torch.train"] and ft1[ft1.index("--device") + 1] == "cuda" and "--threads" not in ft1
    assert ft1[ft1.index("--data") + 1:ft1.index("--data") + 3] == [str(tmp_path / "wide_lamps"), str(tmp_path / "dagger")]
    ev = R.command(by["eval_test_seed1"], tmp_path, a)
    assert ev[1:3] == ["sim", "eval"] and ev[ev.index("--seed") + 1] == "1" and ev[ev.index("--out") + 1] == str(tmp_path / "eval" / "test_seed1.json")


def test_save_and_restore_carry_what_a_fresh_machine_needs(tmp_path):
    work, saved, fresh = tmp_path / "work", tmp_path / "saved", tmp_path / "fresh"
    touch(work / "base_data" / "collect_summary.json")
    touch(work / "base_data" / "synth" / "big.jpg")
    for n in ("final.safetensors", "final.yaml", "metrics.jsonl"):
        touch(work / "base" / n, n)
    for n in ("checkpoint.pt", "config.yaml", "train_args.json"):
        touch(work / "turns" / n, n)
    touch(work / "recipe_state.json", '{"base": {"wall_s": 60.0}}')
    R.save_to(work, saved, R.stages([0]))
    got = sorted(str(p.relative_to(saved)) for p in saved.rglob("*") if p.is_file())
    assert got == ["base/final.safetensors", "base/final.yaml", "base/metrics.jsonl", "recipe_state.json",
                   "turns/checkpoint.pt", "turns/config.yaml", "turns/train_args.json"], "models and checkpoints, never the data"
    R.restore_from(saved, fresh)
    assert (fresh / "turns" / "checkpoint.pt").read_text() == "checkpoint.pt" and R.load_state(fresh) == {"base": {"wall_s": 60.0}}
    # On the fresh machine: base is done, turns resumes, and its data is collected again.
    assert [s.name for s in R.to_run(R.stages([0]), fresh, "turns")] == ["wide_heads", "turns"]
