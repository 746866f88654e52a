"""The recorder's cost: the node at 20 Hz (1 MB camera, 30k-point LiDAR) with the recorder off and on, alternating
in one run (tools/bench_node.py each time): plan rate, camera → candidates and → control p95, node CPU, and RSS.
"On" records continuously (`recorder.sigma_threshold:=0`, every plan a trigger): segments are cut at
`max_buffer_mb` and written all the time, the worst case.

    unshare -n bash -c 'ip link set lo up && .venv/bin/python tools/bench_recorder.py --seconds 60 --rounds 2'
"""
import argparse
import json
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import ros_peer as rp
from machine import cpu_label

ap = argparse.ArgumentParser()
ap.add_argument("--rate", type=float, default=20.0)
ap.add_argument("--seconds", type=float, default=60.0)
ap.add_argument("--rounds", type=int, default=2)
ap.add_argument("--buffer-mb", type=int, default=256)
ap.add_argument("--json", default=str(rp.ROOT / "results" / "bench_recorder.json"))
a = ap.parse_args()
assert rp.in_own_netns(), "run me inside my own network namespace (see the docstring)"

runs = {"off": [], "on": []}
with tempfile.TemporaryDirectory() as tmp:
    for k in range(a.rounds):
        for cfg in ("off", "on"):
            rec = Path(tmp) / f"rec{k}"
            params = ["-p", "recorder.enabled:=true", "-p", f"recorder.directory:={rec}", "-p", "recorder.sigma_threshold:=0.0",
                      "-p", f"recorder.max_buffer_mb:={a.buffer_mb}"] if cfg == "on" else []
            out = Path(tmp) / f"{cfg}{k}.json"
            r = subprocess.run([sys.executable, str(Path(__file__).with_name("bench_node.py")), "--rate", str(a.rate), "--seconds", str(a.seconds),
                                "--json", str(out), *params], capture_output=True, text=True)
            assert r.returncode == 0, r.stdout + r.stderr
            res = json.loads(out.read_text())
            written = sum(f.stat().st_size for f in rec.rglob("*") if f.is_file()) if rec.exists() else 0
            res["recorded_mb"] = written / 1e6
            res["segments"] = len([p for p in rec.iterdir() if p.is_dir()]) if rec.exists() else 0
            runs[cfg].append(res)
            print(f"round {k + 1} recorder {cfg}: {res['output_rate_hz']:.1f} plans/s, e2e p95 {res['e2e_ms']['p95']:.1f} ms, "
                  f"RSS {res['rss_kb'][-1][1] / 1024:.0f} MiB, {res['segments']} segments", flush=True)
            shutil.rmtree(rec, ignore_errors=True)

med = lambda cfg, f: statistics.median(f(r) for r in runs[cfg])  # noqa: E731
rows = [
    ("plans / s", lambda r: r["output_rate_hz"], "{:.1f}"),
    ("control from plans / s", lambda r: r["control_rate_hz"], "{:.1f}"),
    ("camera → candidates p50 ms", lambda r: r["e2e_ms"]["p50"], "{:.1f}"),
    ("camera → candidates p95 ms", lambda r: r["e2e_ms"]["p95"], "{:.1f}"),
    ("camera → control p95 ms", lambda r: r["control_ms"]["p95"], "{:.1f}"),
    ("node CPU, % of one core", lambda r: r["cpu"]["node_pct_of_one_core"], "{:.0f}"),
    ("RSS at the end, MiB", lambda r: r["rss_kb"][-1][1] / 1024, "{:.0f}"),
    ("RSS growth after warm-up, %", lambda r: r["rss_growth_pct_after_warmup"], "{:+.1f}"),
    ("written, MB (segments)", lambda r: r["recorded_mb"], "{:.0f}"),
]
print(f"\n{cpu_label()}; {a.rate:.0f} Hz for {a.seconds:.0f} s a run, {a.rounds} rounds alternating; medians over rounds\n")
print("| | recorder off | recorder on (always recording) |\n|---|---:|---:|")
table = {}
for name, f, fmt in rows:
    table[name] = {cfg: med(cfg, f) for cfg in runs}
    print(f"| {name} | {fmt.format(table[name]['off'])} | {fmt.format(table[name]['on'])} |")
Path(a.json).write_text(json.dumps({"cpu": cpu_label(), "rate_hz": a.rate, "seconds": a.seconds, "rounds": a.rounds, "buffer_mb": a.buffer_mb,
                                    "medians": table, "runs": runs}, indent=1))
