"""``quadrace bench policy``: per-step latency of an exported policy on one CPU core (what flight pays).

Inputs: random observations (normal, raw units) at a hover state x0; for AC-MPC the step includes the cost map, the
warm-started iLQR and the action mapping, exactly what a control tick runs."""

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
        if i == warmup:
            pol.reset_stats()
        obs = rng.normal(size=pol.obs_dim)
        t0 = time.perf_counter()
        pol.step(obs, x0)  # AC-MPC: cost map + warm-started iLQR, the whole per-tick cost
        if i >= warmup:
            times.append(time.perf_counter() - t0)
    ms = np.array(times) * 1e3
    out = {"policy": str(path), "kind": pol.kind, "steps": steps, "mean_ms": float(ms.mean()),
           "p99_ms": float(np.percentile(ms, 99)), "max_ms": float(ms.max()), "budget_ms_at_50hz": 20.0}
    if pol.mpc is not None:
        st = pol.stats
        out |= {"mpc": f"{pol.mpc.kind} N={pol.mpc.N} max_iter={pol.mpc.settings.max_iter}",
                "mpc_iters_mean": st["mpc_iters"] / steps, "mpc_failures": st["mpc_failures"],
                "mpc_unconverged": st["mpc_unconverged"]}
    return out
