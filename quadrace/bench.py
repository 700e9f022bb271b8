"""``quadrace bench env``: control steps/s and physics steps/s of the batched env under random actions, beside
MuJoCo alone on the same model in the same run."""

from __future__ import annotations

import copy
import time

import mujoco
import numpy as np

from quadrace.env import QuadRaceVectorEnv

ROUNDS = 4  # the env and MuJoCo alone take turns, so that both see the same machine load


def bench_env(num_drones: int = 256, seconds: float = 10.0, model: str = "realistic", track: str = "circle",
              seed: int = 0) -> dict:
    """The env for ``seconds`` (s, wall) in ``ROUNDS`` turns; between them ``mj_step`` alone on a copy of the env's
    MuJoCo data after the reset, every drone's weight held by ``xfrc_applied`` at rest (no contacts, nothing but
    MuJoCo), a quarter as long. ``ratio_to_mujoco`` = env physics steps/s over MuJoCo's alone."""
    env = QuadRaceVectorEnv(track, num_drones, model, seed=seed)
    env.reset(seed=seed)
    sim = env.sim
    alone = copy.copy(sim.d)
    ids = sim.world.body_ids
    alone.qvel[:] = 0.0
    alone.xfrc_applied[:] = 0.0
    alone.xfrc_applied[ids, 2] = sim.m.body_mass[ids] * env.drone.gravity
    rng = np.random.default_rng(seed)
    hover = np.tile(env.hover_action, (num_drones, 1))
    noise = rng.normal(size=(64, num_drones, 4)) * np.array([2.0, 1.0, 1.0, 0.5])
    env.step(hover)  # warm-up
    steps = resets = mj_steps = 0
    env_s = mj_s = 0.0
    for r in range(ROUNDS):
        t0 = time.perf_counter()
        while True:
            _, _, term, trunc, _ = env.step(hover + noise[steps % 64])
            resets += int(np.sum(term | trunc))
            steps += 1
            if time.perf_counter() - t0 >= seconds * (r + 1) / ROUNDS - env_s:
                break
        env_s += time.perf_counter() - t0
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < 0.25 * seconds / ROUNDS:
            for _ in range(sim.substeps):
                mujoco.mj_step(sim.m, alone)
            mj_steps += sim.substeps
        mj_s += time.perf_counter() - t0
    ctrl = steps * num_drones / env_s
    physics = ctrl * sim.substeps / num_drones  # world steps/s (each steps all drones)
    mj = mj_steps / mj_s
    return {
        "drones": num_drones,
        "model": model,
        "track": track,
        "substep": _substep_kind(sim),
        "seconds": round(env_s, 3),
        "ctrl_steps_per_s": ctrl,
        "physics_steps_per_s": ctrl * sim.substeps,
        "world_steps_per_s": physics,
        "mujoco_alone_world_steps_per_s": mj,
        "ratio_to_mujoco": physics / mj,
        "episodes_reset": resets,
        "substeps": sim.substeps,
    }


def _substep_kind(sim) -> str:
    """Which physics substep ran: the C++ kernel, the numpy step, or (a world from before quadrace.substep) the
    per-substep numpy calls."""
    sub = getattr(sim, "_sub", None)
    return "per-substep numpy" if sub is None else "C++" if sub.native else "numpy"
