"""The fused physics step flies the world it replaced: recorded trajectories within 1e-12.

``tests/data/world_reference.npz`` was written by the per-substep implementation (one numpy call per term and
drone-major arrays) that ``quadrace.substep`` replaced (its C++ kernel and its numpy step), with
``python tests/test_world_fused.py --write`` at that commit. Each
case flies a few drones on the circle track with seeded random actions hard enough to crash into gates and the
ground (drones reset), randomized plants, the delay line, a gust region, PX4's rate loop and direct rotor commands.
The new steps sum a few products in another order (rounding, ~1e-16 a step); the flights stay within 1e-12.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from quadrace import substep
from quadrace.env import EnvConfig, QuadRaceVectorEnv
from quadrace.rate_controller import PX4RateLoop
from quadrace.sim import RegionForce

REFERENCE = Path(__file__).resolve().parent / "data" / "world_reference.npz"
DRONES, STEPS, EVERY = 4, 80, 5  # drones per case, control steps, a state kept every EVERY steps
TOL = 1e-12

GUST = RegionForce((3.0, -2.0, 0.0), box_max=(np.inf, np.inf, 3.0))  # N, on drones below 3 m
_RANDOM = dict(mass_scale_range=(0.8, 1.2), thrust_coeff_scale_range=(0.85, 1.15), motor_tau_range=(0.02, 0.05),
               inertia_scale_range=(0.8, 1.2), rate_gain_scale_range=(0.7, 1.3))
CASES = {
    "nominal_randomized": ("nominal", EnvConfig(**_RANDOM)),
    "realistic_randomized": ("realistic", EnvConfig(**_RANDOM, latency_range=(0.0, 0.04), drag_scale_range=(0.5, 1.5),
                                                    inflow_scale_range=(0.0, 1.0))),
    "realistic_latency_gust": ("realistic", EnvConfig(latency_range=(0.02, 0.02), disturbances=[GUST])),
    "realistic_px4_loop": ("realistic", EnvConfig(rate_loop=PX4RateLoop(I=(0.2, 0.2, 0.1), D=(0.003, 0.003, 0.0)))),
}


def record(name: str) -> dict[str, np.ndarray]:
    """One case's trajectory: states (STEPS // EVERY, B, 17) [qpos, qvel, rotor speeds], rewards and crash kinds
    (STEPS, B), and the last step's specific force (B, 3) m/s^2."""
    model, cfg = CASES[name]
    env = QuadRaceVectorEnv("circle", DRONES, model, config=cfg, seed=7)
    env.reset(seed=7)
    start = np.concatenate([env.sim.qpos, env.sim.qvel], axis=1)
    t = env.track
    for i in (0, 1):  # drones 0, 1: 1 m before gate i's top bar, flying at it at 4 m/s (a gate crash)
        start[i, :3] = t.gate_pos[i] + t.gate_rot[i] @ [-1.0, 0.0, 0.5 * (t.gate_size[i] + t.gate_bar[i])]
        start[i, 7:10] = 4.0 * t.gate_rot[i][:, 0]
    env.place(start)
    rng = np.random.default_rng(11)
    scale = np.array([4.0, 3.0, 3.0, 1.0])  # hard random commands held for 8 steps: ground crashes, resets
    states, rewards, crashes = [], [], []
    for k in range(STEPS):
        if k % 8 == 0:
            action = env.hover_action + rng.normal(size=(DRONES, 4)) * scale
        _, r, _, _, info = env.step(action)
        rewards.append(r)
        crashes.append(info["crash_reason"])
        if k % EVERY == EVERY - 1:
            s = env.sim
            states.append(np.concatenate([s.qpos, s.qvel, s.rotor_speed], axis=1))
    return {"states": np.array(states), "rewards": np.array(rewards), "crashes": np.array(crashes),
            "specific_force": env.sim.specific_force.copy()}


def record_rotor_commands() -> dict[str, np.ndarray]:
    """The PX4 lockstep path (``Simulator.step_rotor_commands``), realistic model: states (10, B, 17)."""
    env = QuadRaceVectorEnv("circle", DRONES, "realistic", seed=5)
    env.reset(seed=5)
    s, rng = env.sim, np.random.default_rng(3)
    hover = np.sqrt(env.drone.mass * env.drone.gravity / 4 / env.drone.thrust_coeff)
    states = []
    for _ in range(10):
        s.step_rotor_commands(hover * (1.0 + 0.3 * rng.normal(size=(DRONES, 4))), substeps=4)
        states.append(np.concatenate([s.qpos, s.qvel, s.rotor_speed], axis=1))
    return {"states": np.array(states), "specific_force": s.specific_force.copy()}


def record_all() -> dict[str, np.ndarray]:
    out = {}
    for name in CASES:
        out.update({f"{name}/{k}": v for k, v in record(name).items()})
    out.update({f"rotor_commands/{k}": v for k, v in record_rotor_commands().items()})
    return out


@pytest.fixture(scope="module")
def reference():
    with np.load(REFERENCE) as z:
        return {k: z[k] for k in z.files}


@pytest.mark.parametrize("step", ["native", "numpy"])
@pytest.mark.parametrize("name", [*CASES, "rotor_commands"])
def test_fused_step_reproduces_recorded_world(reference, name, step, monkeypatch):
    """Both implementations of the substep (the C++ kernel where built, and numpy) fly the recorded world."""
    if step == "numpy":
        monkeypatch.setattr(substep, "core", None)
    elif substep.core is None:
        pytest.skip("the C++ substep (quadrace._substep) is not built here")
    got = record_rotor_commands() if name == "rotor_commands" else record(name)
    for key, value in got.items():
        ref = reference[f"{name}/{key}"]
        assert value.shape == ref.shape, key
        if key == "crashes":
            assert np.array_equal(value, ref), key
            continue
        # relative to the size where that exceeds 1: rotor speeds are ~1e3 rad/s, where 1e-12 is a few ulps
        err = np.max(np.abs(value - ref) / np.maximum(np.abs(ref), 1.0))
        assert err <= TOL, f"{name}/{key}: max |new - recorded| / max(|recorded|, 1) = {err:.3g}"
        if key == "states":  # positions, attitudes, velocities and body rates: within 1e-12 absolute
            assert np.max(np.abs(value - ref)[..., :13]) <= TOL, key


def test_reference_flies_through_crashes_and_resets(reference):
    """The recorded runs are not trivial: gate and ground crashes happen (so drones reset mid-run)."""
    crashes = np.concatenate([reference[f"{n}/crashes"].ravel() for n in CASES])
    assert np.any(crashes == 1) and np.any(crashes == 2)


if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        raise SystemExit("usage: python tests/test_world_fused.py --write  (records tests/data/world_reference.npz)")
    np.savez_compressed(REFERENCE, **record_all())
    print(f"wrote {REFERENCE}")
