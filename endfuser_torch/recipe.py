"""The default model from nothing: collection → training → export (parity-gated) → evaluation, in one command.

    python -m endfuser_torch.recipe --work runs/recipe             # run, or resume, the whole recipe
    python -m endfuser_torch.recipe --work runs/recipe --until turns
    python -m endfuser_torch.recipe --work runs/recipe --list      # the stages, their state and measured times
    # on a GPU node: the same script, its training stages on the GPU
    python -m endfuser_torch.recipe --work runs/recipe --procs 1 --device cuda

The stages are those of `weights/lite_lamps.safetensors` (weights/README.md), with `endfuser_torch.train` as the
trainer. Collection and evaluation are the Rust synthetic world's (`endfuser sim collect`, `endfuser sim eval`):

    base_data   40 expert routes, light heads hidden, camera-shift twins      → base (7 epochs from scratch)
    wide_heads  20 expert routes, wide twins (2 m, 10°), light heads hidden   → turns (fine-tune of base, turns ×3)
    dagger      20 drives by `turns` with the expert's labels, lamps, seed 3  ┐
    wide_lamps  the wide_heads drives with lamps                              ┴→ ft1 (fine-tune of base) → ft2 (of ft1)
    eval_test_seedS  Leaderboard 1.0 rules on the test set, no safety rule

Each fine-tune is 2 epochs at 3e-4 and 1 at 3e-5 with fresh AdamW moments, the Rust recipe's schedule.

Resume: a stage is done when its marker exists (the collection's collect_summary.json, the training's
final.safetensors, the evaluation's JSON); a stopped training stage goes on from its checkpoint.pt. Only the stages
that an unfinished stage needs are run, so a finished model does not bring its data back. `--save-to DIR` copies
what a later session on a fresh machine needs (the finished models, a stopped stage's checkpoint, the measured
times) into DIR, and `--restore-from DIR` puts it back into --work: commit DIR while a run spans sessions, remove it
when the run ends. The drives are deterministic on one kind of CPU, so data collected again on another kind can
differ slightly.
"""
import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BIN = ROOT / "target" / "release" / "endfuser"

COLLECT = ["--towns", "12", "--scenarios", "2", "--jobs", "2"]
WIDE = ["--shift-max-m", "2", "--shift-max-deg", "10"]
FINETUNE = ["--epochs", "3", "--lr-milestones", "2"]


class Stage:
    """One step of the recipe: `kind` collect / train / eval, the stages whose outputs it reads, and its command."""

    def __init__(self, name, kind, needs, out, args):
        self.name, self.kind, self.needs, self.out, self.args = name, kind, needs, out, args

    def marker(self, work):
        return work / self.out / {"collect": "collect_summary.json", "train": "final.safetensors"}.get(self.kind, "") \
            if self.kind != "eval" else work / self.out

    def done(self, work):
        return self.marker(work).exists()


def stages(eval_seeds):
    w = lambda name: f"{{work}}/{name}/final.safetensors"  # noqa: E731
    s = [
        Stage("base_data", "collect", [], "base_data", ["--routes", "40", "--seed", "0", "--seconds", "200", *COLLECT, "--hide-light-heads"]),
        Stage("wide_heads", "collect", [], "wide_heads", ["--routes", "20", "--seed", "0", "--seconds", "200", *COLLECT, "--hide-light-heads", *WIDE]),
        Stage("wide_lamps", "collect", [], "wide_lamps", ["--routes", "20", "--seed", "0", "--seconds", "200", *COLLECT, *WIDE]),
        Stage("base", "train", ["base_data"], "base", ["--data", "{work}/base_data", "--preset", "lite", "--epochs", "7"]),
        Stage("turns", "train", ["base", "wide_heads"], "turns", ["--init", w("base"), "--data", "{work}/wide_heads", *FINETUNE, "--oversample-turns", "2"]),
        Stage("dagger", "collect", ["turns"], "dagger", ["--policy", "model", "--weights", w("turns"), "--routes", "20", "--seed", "3", "--seconds", "150", *COLLECT, *WIDE]),
        Stage("ft1", "train", ["base", "wide_lamps", "dagger"], "ft1", ["--init", w("base"), "--data", "{work}/wide_lamps", "{work}/dagger", *FINETUNE]),
        Stage("ft2", "train", ["ft1", "wide_lamps", "dagger"], "ft2", ["--init", w("ft1"), "--data", "{work}/wide_lamps", "{work}/dagger", *FINETUNE]),
    ]
    for seed in eval_seeds:
        s.append(Stage(f"eval_test_seed{seed}", "eval", ["ft2"], f"eval/test_seed{seed}.json",
                       ["--agent", "model", "--weights", w("ft2"), "--set", "test", "--seed", str(seed), "--jobs", "2", "--infer-every", "2",
                        "--lambda", "none", "--route-dir", f"{{work}}/eval/routes_seed{seed}"]))
    return s


def to_run(all_stages, work, until):
    """The stages to run for `until` (default: the recipe's ends, the stages nothing else needs), in order: each
    target not done, and what it needs that is not done, transitively. A done stage brings back nothing it needed."""
    by = {s.name: s for s in all_stages}
    ends = [s.name for s in all_stages if not any(s.name in o.needs for o in all_stages)]
    want, stack = set(), [until] if until else ends
    while stack:
        n = stack.pop()
        if n in want or by[n].done(work):
            continue
        want.add(n)
        stack.extend(by[n].needs)
    return [s for s in all_stages if s.name in want]


def command(stage, work, a):
    args = [x.replace("{work}", str(work)) for x in stage.args]
    out = work / stage.out
    if stage.kind == "collect":
        return [str(BIN), "sim", "collect", "--out", str(out), *args]
    if stage.kind == "eval":
        out.parent.mkdir(parents=True, exist_ok=True)
        return [str(BIN), "sim", "eval", "--out", str(out), *args]
    launcher = [sys.executable, "-m", "endfuser_torch.train"] if a.procs == 1 else \
        [str(Path(sys.executable).with_name("torchrun")), "--standalone", f"--nproc_per_node={a.procs}", "-m", "endfuser_torch.train"]
    resume = ["--resume"] if (out / "checkpoint.pt").exists() else []
    threads = ["--threads", str(a.threads)] if a.threads else []
    return [*launcher, "--out", str(out), *args, "--batch-size", "16", "--noises-per-frame", "4", "--seed", "0", "--workers", str(a.workers),
            "--device", a.device, "--checkpoint-every", "100", *threads, *resume]


def load_state(work):
    p = work / "recipe_state.json"
    return json.loads(p.read_text()) if p.exists() else {}


def save_state(work, state):
    (work / "recipe_state.json").write_text(json.dumps(state, indent=2) + "\n")


def save_to(work, dest, all_stages):
    """What a fresh machine needs to go on: the finished models, a stopped training's checkpoint, the times."""
    dest.mkdir(parents=True, exist_ok=True)
    for s in all_stages:
        if s.kind != "train":
            continue
        src = work / s.out
        names = ["final.safetensors", "final.yaml", "metrics.jsonl", "curves.png"] if s.done(work) else ["checkpoint.pt", "config.yaml", "metrics.jsonl", "train_args.json"]
        for n in names:
            if (src / n).exists():
                (dest / s.out).mkdir(exist_ok=True)
                shutil.copy2(src / n, dest / s.out / n)
    for s in all_stages:
        if s.kind == "eval" and s.done(work):
            (dest / "eval").mkdir(exist_ok=True)
            shutil.copy2(work / s.out, dest / s.out)
    if (work / "recipe_state.json").exists():
        shutil.copy2(work / "recipe_state.json", dest / "recipe_state.json")


def restore_from(src, work):
    for p in sorted(src.rglob("*")):
        if p.is_file():
            q = work / p.relative_to(src)
            if not q.exists():
                q.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(p, q)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("runs/recipe"))
    ap.add_argument("--until", help="run only what this stage needs, then it")
    ap.add_argument("--eval-seeds", type=int, nargs="*", default=[0], help="test-set evaluations of the result (none: skip)")
    ap.add_argument("--procs", type=int, default=2, help="training processes (torchrun; 1 runs python directly)")
    ap.add_argument("--workers", type=int, default=2, help="loader processes per training process")
    ap.add_argument("--threads", type=int, default=1, help="intra-op threads per training process (0: the trainer's default)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--save-to", type=Path, help="after the run (or its stop), copy what resuming needs here")
    ap.add_argument("--restore-from", type=Path, help="before the run, copy a --save-to folder into --work")
    ap.add_argument("--list", action="store_true", help="print the stages and their state, run nothing")
    a = ap.parse_args(argv)
    work = a.work.resolve()
    work.mkdir(parents=True, exist_ok=True)
    all_stages = stages(a.eval_seeds)
    names = [s.name for s in all_stages]
    if a.until and a.until not in names:
        ap.error(f"--until: no stage {a.until!r} (stages: {', '.join(names)})")
    if a.restore_from:
        restore_from(a.restore_from, work)
    state = load_state(work)
    if a.list:
        for s in all_stages:
            t = state.get(s.name, {}).get("wall_s")
            print(f"{s.name:18s} {s.kind:8s} {'done' if s.done(work) else 'todo':5s} {'' if t is None else f'{t / 60:6.1f} min'}  needs {', '.join(s.needs) or '-'}")
        return 0
    if not BIN.exists():
        sys.exit(f"{BIN} is missing: run launch_scripts/setup.sh")
    plan = to_run(all_stages, work, a.until)
    (work / "logs").mkdir(exist_ok=True)
    from tqdm import tqdm

    rc = 0
    bar = tqdm(plan, desc="recipe", unit="stage", dynamic_ncols=True)
    try:
        for s in bar:
            bar.set_postfix(stage=s.name)
            cmd = command(s, work, a)
            log = work / "logs" / f"{s.name}.log"
            tqdm.write(f"[recipe] {s.name}: {' '.join(cmd)}  (log: {log})")
            t0 = time.time()
            with open(log, "a") as f:
                r = subprocess.run(cmd, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT)
            dt = time.time() - t0
            st = state.setdefault(s.name, {"wall_s": 0.0})
            st["wall_s"] = st.get("wall_s", 0.0) + dt
            st["cpu"] = cpu_model()
            save_state(work, state)
            if r.returncode != 0 or not s.done(work):
                tqdm.write(f"[recipe] {s.name} failed (exit {r.returncode}); see {log}. Run again to resume.")
                rc = r.returncode or 1
                break
            tqdm.write(f"[recipe] {s.name} done in {dt / 60:.1f} min")
    finally:
        bar.close()
        if a.save_to:
            save_to(work, a.save_to, all_stages)
    return rc


def cpu_model():
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return f"{line.split(':', 1)[1].strip()} x{os.cpu_count()}"
    except OSError:
        pass
    return "unknown"


if __name__ == "__main__":
    sys.exit(main())
