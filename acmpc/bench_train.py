"""``quadrace bench train``: wall time per training sample of AC-MPC vs AC-MLP (same env, same PPO settings)."""

from __future__ import annotations

import tempfile

import numpy as np

from acmpc.config import TrainConfig
from acmpc.ppo import Trainer


def bench_train(agents: list[str], track: str = "circle", drones: int = 100, iterations: int = 2,
                n_steps: int = 50, seed: int = 0, hidden: list[int] | None = None, horizon: int = 2,
                threads: int = 1) -> list[dict]:
    """``threads``: torch intra-op threads (the trainer's ``threads``; 0 = torch's default, all cores)."""
    rows = []
    for agent in agents:
        cfg = TrainConfig(track=track, agent=agent, drones=drones, n_steps=n_steps, iterations=iterations + 1,
                          minibatch_size=min(25_000, drones * n_steps), seed=seed, hidden=hidden or [512, 512],
                          horizon=horizon, threads=threads)
        with tempfile.TemporaryDirectory() as tmp:
            tr = Trainer(cfg, tmp, quiet=True)
            hist = tr.train(progress=False)[1:]  # the first iteration warms up
        rows.append({
            "agent": agent, "horizon": horizon if agent == "acmpc" else None,
            "samples_per_iteration": cfg.samples_per_iteration,
            "samples_per_s": float(np.mean([h["samples_per_s"] for h in hist])),
            "rollout_s": float(np.mean([h["rollout_s"] for h in hist])),
            "update_s": float(np.mean([h["update_s"] for h in hist])),
            "mpc_solve_ms": float(np.mean([h["mpc_solve_ms"] for h in hist])),
        })
    return rows


def bench_train_ranks(nproc: int, argv: list[str]) -> list[dict]:
    """``quadrace bench train ARGV --json`` as ``nproc`` torchrun ranks (one thread each); rank 0's rows."""
    import json
    import os

    from acmpc.launch import check_nproc, run_torchrun

    check_nproc(nproc)
    res = run_torchrun(nproc, 0, ["bench", "train", *argv], env=dict(os.environ, OMP_NUM_THREADS="1"),
                       capture_output=True, text=True)
    lines = [line for line in res.stdout.splitlines() if line.startswith("[")]
    if res.returncode != 0 or not lines:
        raise RuntimeError(f"bench train with {nproc} ranks failed:\n{res.stderr[-3000:]}")
    return json.loads(lines[-1])
