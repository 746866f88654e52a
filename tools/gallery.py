#!/usr/bin/env python3
"""Gallery of the highest-variance frames from `sim eval --gallery`: the 128 candidates on the LiDAR BEV the model
saw (forward up, ego at the centre, the selected candidate in magenta), and Gaussian KDEs (Scott's bandwidth) of
the candidate speeds and yaws with the selected candidate marked. Usage: tools/gallery.py gallery.json out.png [n]"""
import json

from cli import positional

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

argv = positional(__doc__, 2, 3)
frames = json.load(open(argv[0]))[: int(argv[2]) if len(argv) > 2 else 6]


def kde(x, grid):
    x = np.asarray(x, float)
    bw = max(x.std(ddof=1) * len(x) ** (-1 / 5), 1e-3)
    return np.exp(-0.5 * ((grid[:, None] - x[None]) / bw) ** 2).sum(1) / (len(x) * bw * np.sqrt(2 * np.pi))


fig, axes = plt.subplots(len(frames), 3, figsize=(13, 4 * len(frames)), squeeze=False, gridspec_kw={"width_ratios": [1.2, 1, 1]})
for row, f in zip(axes, frames):
    bev = np.asarray(f["bev"], float).reshape(256, 256)  # rows: CARLA y (right) from −32 m; columns: x from −32 m
    # Show forward up and the ego's left on the left: image row = −x, image column = y.
    row[0].imshow(bev.T[::-1], cmap="gray_r", extent=[-32, 32, -32, 32], vmin=0, vmax=1)
    for i, c in enumerate(f["candidates"]):
        c = np.asarray(c)
        sel = i == f["selected"]
        row[0].plot(c[:, 1], c[:, 0], "-", color="magenta" if sel else "tab:cyan", lw=2.0 if sel else 0.6, alpha=1.0 if sel else 0.35, zorder=3 if sel else 2)
    row[0].plot(0, 0, "r^", ms=8)
    row[0].set(xlim=(-16, 16), ylim=(-6, 26), xlabel="y (m, CARLA: right)", ylabel="x (m, forward)")
    tags = [t for t, on in (("junction", f["junction"]), ("interaction", f["interaction"]), ("safety brake", f["safety_brake"])) if on]
    row[0].set_title(f"{f['route']} t={f['t']:.1f} s, v={f['speed']:.1f} m/s\nσ²_s={f['sigma2_s']:.2f} {' · '.join(tags)}", fontsize=9)
    for ax, key, unit in ((row[1], "speeds", "m/s"), (row[2], "yaws_deg", "deg (CARLA: right +)")):
        x = np.asarray(f[key])
        g = np.linspace(x.min() - 1, x.max() + 1, 300)
        ax.fill_between(g, kde(x, g), alpha=0.4)
        ax.plot(x, np.zeros_like(x), "|", color="k", alpha=0.4)
        if f["selected"] is not None:
            ax.axvline(x[f["selected"]], color="magenta", lw=2, label="selected")
        ax.set(xlabel=f"candidate {key.split('_')[0].rstrip('s')} ({unit})", ylabel="density")
        ax.legend(fontsize=8)
fig.tight_layout()
fig.savefig(argv[1], dpi=90)
print(f"wrote {argv[1]}")
