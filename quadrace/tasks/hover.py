"""Hover / stabilization task (the AC-MPC paper's first task): reach and hold a target point.

Reward per control step, quadratic in the state error with an alive bonus so that staying in the air pays:
    r = 1 - min(||p - p*||^2 + 0.1 ||v||^2 + 0.01 ||omega||^2 + 0.1 ||R - I||_F^2 / 2, 3),   -10 on a crash.
(The rotation term penalises tilt and yaw away from level; 1 - cos of the tilt angle appears as ||R - I||^2 / 4.)
Observation (18, float32): p - p* (3), v (3), R (9, row-major), omega (3).
Success (eval): within 0.1 m and 0.1 m/s of the target at the episode's end.
"""

from __future__ import annotations

import numpy as np

OBS_DIM = 18
CRASH_REWARD = -10.0
W_POS, W_VEL, W_OMEGA, W_ROT = 1.0, 0.1, 0.01, 0.1
COST_CAP = 3.0


def observation(target: np.ndarray, p: np.ndarray, R: np.ndarray, v: np.ndarray, omega: np.ndarray) -> np.ndarray:
    B = p.shape[0]
    return np.concatenate([p - target, v, R.reshape(B, 9), omega], axis=1).astype(np.float32)


def state_cost(target: np.ndarray, p: np.ndarray, R: np.ndarray, v: np.ndarray, omega: np.ndarray) -> np.ndarray:
    """Quadratic state cost, batched over leading dims: p, v, omega (..., 3), R (..., 3, 3) -> (...)."""
    rot = np.sum((R - np.eye(3)) ** 2, axis=(-2, -1))
    return (W_POS * np.sum((p - target) ** 2, axis=-1) + W_VEL * np.sum(v**2, axis=-1)
            + W_OMEGA * np.sum(omega**2, axis=-1) + 0.5 * W_ROT * rot)


def step_reward(target: np.ndarray, p: np.ndarray, R: np.ndarray, v: np.ndarray, omega: np.ndarray) -> np.ndarray:
    return 1.0 - np.minimum(state_cost(target, p, R, v, omega), COST_CAP)


def is_success(target: np.ndarray, p: np.ndarray, v: np.ndarray, pos_tol: float = 0.1,
               vel_tol: float = 0.1) -> np.ndarray:
    return (np.linalg.norm(p - target, axis=-1) <= pos_tol) & (np.linalg.norm(v, axis=-1) <= vel_tol)
