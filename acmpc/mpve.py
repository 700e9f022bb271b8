"""Model-Predictive Value Expansion (Feinberg et al. 2018) on the MPC's own predictions.

At a rollout state x_0 the MPC predicts x_1..x_H (H = N - 1 dynamics steps). With rewards r_k evaluated on the
predicted trajectory by the task's batched reward functions and a bootstrap value V(x_H), the TD-(H-t) targets

    y_t = sum_{k=t}^{H-1} gamma^(k-t) r_k + gamma^(H-t) V(x_H),     t = 0..H-1,

train the critic on real (t = 0) and imagined (t >= 1) states: L = mean_t (V(x_t) - y_t)^2.
"""

from __future__ import annotations

import numpy as np
import torch

from quadrace.rotations import quat_to_matrix
from quadrace.tasks import hover, racing
from quadrace.track import Track


def predicted_obs_and_rewards(track: Track, x_pred: np.ndarray, p0: np.ndarray, gate_idx: np.ndarray,
                              omega: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Observations (H+1, B, obs_dim) of x_0..x_H and rewards (H, B) along an MPC prediction.

    x_pred (N, B, nx) drone-centred predicted states [p, q, v, ...] (N = H + 1), p0 (B, 3) world position of
    x_0, gate_idx (B,) the target gate at x_0, omega (H+1, B, 3) body rates at steps 0..H (rotor model: from
    the state; ctbr: the measured rate at step 0, then its rate inputs).
    """
    p = x_pred[..., :3] + p0[None]
    R = quat_to_matrix(x_pred[..., 3:7])
    v = x_pred[..., 7:10]
    H, B = x_pred.shape[0] - 1, x_pred.shape[1]
    if track.task == "hover":
        rewards = hover.step_reward(track.target, p[1:], R[1:], v[1:], omega[1:])
        obs = np.stack([hover.observation(track.target, p[t], R[t], v[t], omega[t]) for t in range(H + 1)])
        return obs, rewards
    rewards = racing.trajectory_rewards(track, gate_idx, p, omega[1:])
    passed = track.crossed(np.broadcast_to(gate_idx, (H, B)), p[:-1], p[1:])
    idx = gate_idx[None] + np.concatenate([np.zeros((1, B), dtype=np.int64), np.cumsum(passed, axis=0)], axis=0)
    corners = track.gate_corners()
    obs = np.stack([racing.observation(track, corners, idx[t], p[t], R[t], v[t]) for t in range(H + 1)])
    return obs, rewards


def mpve_targets(rewards: torch.Tensor, v_last: torch.Tensor, gamma: float) -> torch.Tensor:
    """rewards (H, B), v_last (B,) = V(x_H) -> targets (H, B) for V(x_0..x_{H-1})."""
    H = rewards.shape[0]
    out = torch.empty_like(rewards)
    acc = v_last
    for t in reversed(range(H)):  # H = N - 1 is tiny (1..9)
        acc = rewards[t] + gamma * acc
        out[t] = acc
    return out
