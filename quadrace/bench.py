"""``quadrace bench env``: control steps/s and physics steps/s of the batched env under random actions."""

from __future__ import annotations

import time

import numpy as np

from quadrace.env import QuadRaceVectorEnv


def bench_env(num_drones: int = 256, seconds: float = 10.0, model: str = "realistic", track: str = "circle",
              seed: int = 0) -> dict:
    env = QuadRaceVectorEnv(track, num_drones, model, seed=seed)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    hover = np.tile(env.hover_action, (num_drones, 1))
    noise = rng.normal(size=(64, num_drones, 4)) * np.array([2.0, 1.0, 1.0, 0.5])
    env.step(hover)  # warm-up
    steps, resets = 0, 0
    t0 = time.perf_counter()
    while True:
        _, _, term, trunc, _ = env.step(hover + noise[steps % 64])
        resets += int(np.sum(term | trunc))
        steps += 1
        elapsed = time.perf_counter() - t0
        if elapsed >= seconds:
            break
    ctrl = steps * num_drones / elapsed
    return {
        "drones": num_drones,
        "model": model,
        "track": track,
        "seconds": round(elapsed, 3),
        "ctrl_steps_per_s": ctrl,
        "physics_steps_per_s": ctrl * env.sim.substeps,
        "episodes_reset": resets,
        "substeps": env.sim.substeps,
    }
