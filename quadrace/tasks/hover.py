"""Hover / stabilization task (the AC-MPC paper's first task): reach and hold a target point.

Reward per control step, from a quadratic state cost e (no cap, so the gradient never vanishes far away), with the
weights of ``HoverReward`` (defaults below):
    e = 2 ||p - p*||^2 + 0.2 ||v||^2 + 0.01 ||omega||^2 + 0.05 ||R - I||_F^2,
    r = 1 / (1 + e)  (= 1 - e + O(e^2) near the target),   -10 on a crash.
Named terms: ``state`` = 1 / (1 + e) (0 on a crash step) and ``crash`` (-10 on a crash step, else 0).
r is in (0, 1]: staying in the air always pays more than crashing. (A plain negative quadratic reward made
PPO prefer early crashes to long episodes of negative reward.) ||R - I||_F^2 = 4 (1 - cos angle) penalises
tilt and yaw away from level.
Observation (18, float32): p - p* (3), v (3), R (9, row-major), omega (3).
Success (eval): within 0.1 m and 0.1 m/s of the target at the episode's end.

``HoverTask`` is the ``quadrace.tasks.base.Task`` over these functions (stage always 0, never finished early).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from quadrace import ConfigError
from quadrace.tasks.base import RewardWeights, StepResult

OBS_DIM = 18
TERMS = ("state", "crash")  # the reward's terms, in summation order


@dataclass(frozen=True)
class HoverReward(RewardWeights):
    """Weights of the hover reward: the state cost's (>= 0, so that e >= 0 and r in (0, 1]) and the crash reward."""

    pos: float = 2.0  # per m^2 of ||p - p*||^2
    vel: float = 0.2  # per (m/s)^2
    rate: float = 0.01  # per (rad/s)^2
    rot: float = 0.05  # per unit of ||R - I||_F^2 (4 (1 - cos angle))
    crash: float = -10.0  # a crash step's reward

    def __post_init__(self):
        super().__post_init__()
        for name in ("pos", "vel", "rate", "rot"):
            if getattr(self, name) < 0:
                raise ConfigError(f"reward weight '{name}' (HoverReward) must be >= 0 (a cost weight), "
                                  f"got {getattr(self, name)!r}")


DEFAULT_REWARD = HoverReward()


def observation(target: np.ndarray, p: np.ndarray, R: np.ndarray, v: np.ndarray, omega: np.ndarray) -> np.ndarray:
    lead = p.shape[:-1]  # (B,) or (H+1, B) for predicted trajectories
    return np.concatenate([p - target, v, R.reshape(*lead, 9), omega], axis=-1).astype(np.float32)


def state_cost(target: np.ndarray, p: np.ndarray, R: np.ndarray, v: np.ndarray, omega: np.ndarray,
               weights: HoverReward = DEFAULT_REWARD) -> np.ndarray:
    """Quadratic state cost, batched over leading dims: target (3,) m, p (..., 3) m, v (..., 3) m/s, omega (..., 3)
    rad/s, R (..., 3, 3) -> (...)."""
    w = weights
    rot = np.sum((R - np.eye(3)) ** 2, axis=(-2, -1))
    return (w.pos * np.sum((p - target) ** 2, axis=-1) + w.vel * np.sum(v**2, axis=-1)
            + w.rate * np.sum(omega**2, axis=-1) + w.rot * rot)


def step_reward(target: np.ndarray, p: np.ndarray, R: np.ndarray, v: np.ndarray, omega: np.ndarray,
                weights: HoverReward = DEFAULT_REWARD) -> np.ndarray:
    """The ``state`` term 1 / (1 + e) (...) of ``state_cost``'s e (same shapes); no crash term."""
    return 1.0 / (1.0 + state_cost(target, p, R, v, omega, weights))


def is_success(target: np.ndarray, p: np.ndarray, v: np.ndarray, pos_tol: float = 0.1,
               vel_tol: float = 0.1) -> np.ndarray:
    return (np.linalg.norm(p - target, axis=-1) <= pos_tol) & (np.linalg.norm(v, axis=-1) <= vel_tol)


class HoverTask:
    """Reach and hold ``track.target`` (``quadrace.tasks.base.Task``)."""

    name = "hover"
    obs_dim = OBS_DIM
    reward_terms = TERMS
    shows_lap_time = False
    ends_by_time = True  # an episode/flight lasts its time limit
    default_track = "hover"  # the shipped track this task is tested and demonstrated on
    SUCCESS_KEY = "hover_within_0.1m_0.1mps"

    def __init__(self, track, weights: HoverReward | dict[str, float] | None = None):
        """``weights``: None (the defaults), a ``HoverReward`` or {name: weight} changing some of them."""
        self.track = track
        self.target = track.target
        self.weights = HoverReward.build(weights, self.name)

    @property
    def crash_reward(self) -> float:
        return self.weights.crash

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
        crash = self.weights.crash
        reward = step_reward(self.target, p, R, v, omega, self.weights)
        terms = {"state": np.where(crashed, 0.0, reward), "crash": np.where(crashed, crash, 0.0)}
        return StepResult(np.where(crashed, crash, reward), stage, np.zeros(p.shape[0], dtype=bool), terms)

    def success(self, done, crashed, finished, start_stage, p, v) -> np.ndarray:
        return done & ~crashed & is_success(self.target, p, v)

    def progress(self, stage, start_stage) -> np.ndarray:
        return np.zeros(np.shape(stage), dtype=np.int64)

    def predicted(self, stage, p, R, v, omega) -> tuple[np.ndarray, np.ndarray]:
        rewards = step_reward(self.target, p[1:], R[1:], v[1:], omega[1:], self.weights)
        return observation(self.target, p, R, v, omega), rewards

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
