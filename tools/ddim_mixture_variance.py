#!/usr/bin/env python3
"""How much of a stop/go mixture's speed variance DDIM keeps with the *exact* x0-predictor, under lite's global
trajectory range and under per-waypoint ranges (`diffusion.waypoint_ranges`). Independent of the crate (numpy);
`tests/sampler.rs` checks the 2-step numbers with the crate's sampler.

Futures: 8 waypoints' x, 0.25 s apart, std 0.1 m; half stand (x = 0), half drive at 5 m/s. Algorithm 1's speed
‖wp1 − wp3‖·2 is 0 or 5 m/s, variance 6.25. K = 100 squared-cosine schedule, trailing DDIM steps, η = 0, x̂0 clipped
to [−1, 1] as the model clips. usage: .venv/bin/python tools/ddim_mixture_variance.py"""
import numpy as np

K = 100
abar_t = lambda t: np.cos((t + 0.008) / 1.008 * np.pi / 2) ** 2
ABAR = np.cumprod(1 - np.minimum(1 - abar_t(np.arange(1, K + 1) / K) / abar_t(np.arange(K) / K), 0.999))


def kept_variance(centre, half, steps, n=4000, seed=0):
    rng = np.random.default_rng(seed)
    mus = (np.stack([np.zeros(8), 1.25 * np.arange(1, 9)]) - centre) / half
    s2 = (0.1 / half) ** 2
    logw = np.log([0.5, 0.5])

    def x0_hat(x, a):
        var = a * s2 + 1 - a
        ll = -0.5 * (((x[:, None] - np.sqrt(a) * mus[None]) ** 2) / var).sum(-1) + logw
        r = np.exp(ll - ll.max(1, keepdims=True))
        r /= r.sum(1, keepdims=True)
        comp = mus[None] + (np.sqrt(a) * s2 / var) * (x[:, None] - np.sqrt(a) * mus[None])
        return np.clip((r[..., None] * comp).sum(1), -1, 1)

    ks = [round(K - i * K / steps) - 1 for i in range(steps)]
    x = rng.standard_normal((n, 8))
    for i, k in enumerate(ks):
        a, ap = ABAR[k], (ABAR[ks[i + 1]] if i + 1 < len(ks) else 1.0)
        x0 = x0_hat(x, a)
        x = np.sqrt(ap) * x0 + np.sqrt(1 - ap) * (x - np.sqrt(a) * x0) / np.sqrt(1 - a)
    m = x * half + centre
    return (np.abs(m[:, 3] - m[:, 1]) * 2).var()


k = np.arange(8)
ranges = {"lite (x ∈ [−4, 28] for every waypoint)": (12.0, 16.0),
          "per waypoint (x ∈ [−1, 2(k+1)+1])": (k + 1.0, k + 2.0)}
print("| ranges | " + " | ".join(f"{s} steps" for s in (2, 3, 4, 10)) + " |\n|---|---:|---:|---:|---:|")
for name, (c, h) in ranges.items():
    print(f"| {name} | " + " | ".join(f"{kept_variance(c, h, s):.2f}" for s in (2, 3, 4, 10)) + " |")
print("\nof the mixture's 6.25 (m/s)²")
