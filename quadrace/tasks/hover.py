"""Hover / stabilization task (the AC-MPC paper's first task): reach and hold a target point.

Reward per control step, from a quadratic state cost e (no cap, so the gradient never vanishes far away):
    e = 2 ||p - p*||^2 + 0.2 ||v||^2 + 0.01 ||omega||^2 + 0.05 ||R - I||_F^2,
    r = 1 / (1 + e)  (= 1 - e + O(e^2) near the target),   -10 on a crash.
r is in (0, 1]: staying in the air always pays more than crashing. (A plain negative quadratic reward made
PPO prefer early crashes to long episodes of negative reward.) ||R - I||_F^2 = 4 (1 - cos angle) penalises
tilt and yaw away from level.
Observation (18, float32): p - p* (3), v (3), R (9, row-major), omega (3).
Success (eval): within 0.1 m and 0.1 m/s of the target at the episode's end.

``HoverTask`` is the ``quadrace.tasks.base.Task`` over these functions (stage always 0, never finished early).
"""

from __future__ import annotations

import numpy as np

from quadrace.tasks.base import StepResult

OBS_DIM = 18
CRASH_REWARD = -10.0
W_POS, W_VEL, W_OMEGA, W_ROT = 2.0, 0.2, 0.01, 0.05


def observation(target: np.ndarray, p: np.ndarray, R: np.ndarray, v: np.ndarray, omega: np.ndarray) -> np.ndarray:
    lead = p.shape[:-1]  # (B,) or (H+1, B) for predicted trajectories
    return np.concatenate([p - target, v, R.reshape(*lead, 9), omega], axis=-1).astype(np.float32)


def state_cost(target: np.ndarray, p: np.ndarray, R: np.ndarray, v: np.ndarray, omega: np.ndarray) -> np.ndarray:
    """Quadratic state cost, batched over leading dims: p, v, omega (..., 3), R (..., 3, 3) -> (...)."""
    rot = np.sum((R - np.eye(3)) ** 2, axis=(-2, -1))
    return (W_POS * np.sum((p - target) ** 2, axis=-1) + W_VEL * np.sum(v**2, axis=-1)
            + W_OMEGA * np.sum(omega**2, axis=-1) + W_ROT * rot)


def step_reward(target: np.ndarray, p: np.ndarray, R: np.ndarray, v: np.ndarray, omega: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + state_cost(target, p, R, v, omega))


def is_success(target: np.ndarray, p: np.ndarray, v: np.ndarray, pos_tol: float = 0.1,
               vel_tol: float = 0.1) -> np.ndarray:
    return (np.linalg.norm(p - target, axis=-1) <= pos_tol) & (np.linalg.norm(v, axis=-1) <= vel_tol)


class HoverTask:
    """Reach and hold ``track.target`` (``quadrace.tasks.base.Task``)."""

    name = "hover"
    obs_dim = OBS_DIM
    crash_reward = CRASH_REWARD
    shows_lap_time = False
    ends_by_time = True  # an episode/flight lasts its time limit
    default_track = "hover"  # the shipped track this task is tested and demonstrated on
    SUCCESS_KEY = "hover_within_0.1m_0.1mps"

    def __init__(self, track):
        self.track = track
        self.target = track.target

    def start_centre(self) -> np.ndarray:
        return self.target

    def start_tilt(self, cfg) -> float:
        return cfg.hover_tilt_max  # "random attitude" starts

    def curriculum_starts(self, rng, p, v, prob) -> np.ndarray:
        return np.zeros(p.shape[0], dtype=np.int64)

    def observation(self, stage, p, R, v, omega) -> np.ndarray:
        return observation(self.target, p, R, v, omega)

    def advance(self, stage, p_prev, p) -> np.ndarray:
        return np.zeros(np.shape(stage), dtype=bool)

    def step(self, stage, start_stage, p_prev, p, R, v, omega, crashed) -> StepResult:
        reward = step_reward(self.target, p, R, v, omega)
        return StepResult(np.where(crashed, CRASH_REWARD, reward), stage, np.zeros(p.shape[0], dtype=bool))

    def success(self, done, crashed, finished, start_stage, p, v) -> np.ndarray:
        return done & ~crashed & is_success(self.target, p, v)

    def progress(self, stage, start_stage) -> np.ndarray:
        return np.zeros(np.shape(stage), dtype=np.int64)

    def predicted(self, stage, p, R, v, omega) -> tuple[np.ndarray, np.ndarray]:
        return observation(self.target, p, R, v, omega), step_reward(self.target, p[1:], R[1:], v[1:], omega[1:])

    def eval_metrics(self, final_p, final_v, crash) -> dict[str, float]:
        ok = is_success(self.target, final_p, final_v) & (crash == 0)
        return {self.SUCCESS_KEY: float(ok.mean()),
                "final_pos_err_mean": float(np.linalg.norm(final_p - self.target, axis=1).mean())}

    @staticmethod
    def format_metrics(summary) -> list[str]:
        return [f"  hover success  {100 * summary[HoverTask.SUCCESS_KEY]:.1f} % (0.1 m, 0.1 m/s), "
                f"mean final error {summary['final_pos_err_mean']:.3f} m"]

    def flight_metrics(self, positions) -> dict:
        if len(positions) == 0:
            return {}
        e = np.linalg.norm(np.asarray(positions) - self.target, axis=1)
        tail = e[len(e) // 2:]  # after the first half: the steady hold
        return {"hold_error_m": {"mean": float(e.mean()), "max": float(e.max()), "final": float(e[-1]),
                                 "second_half_mean": float(tail.mean()), "second_half_max": float(tail.max())}}
