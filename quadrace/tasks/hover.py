"""Hover / stabilization task (the AC-MPC paper's first task): reach and hold a target point.

Reward per control step, from a quadratic state cost e (no cap, so the gradient never vanishes far away):
    e = 2 ||p - p*||^2 + 0.2 ||v||^2 + 0.01 ||omega||^2 + 0.05 ||R - I||_F^2,
    r = 1 / (1 + e)  (= 1 - e + O(e^2) near the target),   -10 on a crash.
r is in (0, 1]: staying in the air always pays more than crashing. (A plain negative quadratic reward made
PPO prefer early crashes to long episodes of negative reward.) ||R - I||_F^2 = 4 (1 - cos angle) penalises
tilt and yaw away from level.
Observation (18, float32): p - p* (3), v (3), R (9, row-major), omega (3).
Success (eval): within 0.1 m and 0.1 m/s of the target at the episode's end.
"""

from __future__ import annotations

import numpy as np

OBS_DIM = 18
CRASH_REWARD = -10.0
W_POS, W_VEL, W_OMEGA, W_ROT = 2.0, 0.2, 0.01, 0.05


def observation(target: np.ndarray, p: np.ndarray, R: np.ndarray, v: np.ndarray, omega: np.ndarray) -> np.ndarray:
    B = p.shape[0]
    return np.concatenate([p - target, v, R.reshape(B, 9), omega], axis=1).astype(np.float32)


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
