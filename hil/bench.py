"""``quadrace bench policy``: per-step latency of an exported policy on one CPU core (what flight pays)."""

from __future__ import annotations

import time

import numpy as np

from hil.export import load_policy


def bench_policy(path: str, steps: int = 500, warmup: int = 20, seed: int = 0) -> dict[str, float]:
    import torch

    torch.set_num_threads(1)  # one core: the flight computer's budget, and no thread-pool jitter
    pol = load_policy(path)
    rng = np.random.default_rng(seed)
    x0 = np.zeros(pol.nx)
    if pol.nx >= 7:
        x0[3] = 1.0
    times = []
    for i in range(warmup + steps):
        obs = rng.normal(size=pol.obs_dim)
        t0 = time.perf_counter()
        pol.act(obs, x0)
        if i >= warmup:
            times.append(time.perf_counter() - t0)
    ms = np.array(times) * 1e3
    return {"policy": str(path), "kind": pol.manifest["kind"], "steps": steps, "mean_ms": float(ms.mean()),
            "p99_ms": float(np.percentile(ms, 99)), "max_ms": float(ms.max()), "budget_ms_at_50hz": 20.0}
