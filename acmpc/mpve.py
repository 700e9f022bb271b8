"""Model-Predictive Value Expansion (Feinberg et al. 2018) on the MPC's own predictions.

At a rollout state x_0 the MPC predicts x_1..x_H (H = N - 1 dynamics steps). With rewards r_k evaluated on the
predicted trajectory by the task's batched reward functions and a bootstrap value V(x_H), the TD-(H-t) targets

    y_t = sum_{k=t}^{H-1} gamma^(k-t) r_k + gamma^(H-t) V(x_H),     t = 0..H-1,

train the critic on real (t = 0) and imagined (t >= 1) states: L = mean_t (V(x_t) - y_t)^2.
"""

from __future__ import annotations

import numpy as np
import torch

from acmpc.dynamics import rate_is_state
from quadrace.rotations import quat_to_matrix
from quadrace.tasks import Task, make_task
from quadrace.track import Track


def predicted_obs_and_rewards(task: Task | Track, x_pred: np.ndarray, p0: np.ndarray, gate_idx: np.ndarray,
                              omega: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Observations (H+1, B, obs_dim) of x_0..x_H and rewards (H, B) along an MPC prediction.

    x_pred (N, B, nx) drone-centred predicted states [p, q, v, ...] (N = H + 1), p0 (B, 3) world position of
    x_0, gate_idx (B,) the target gate at x_0, omega (H+1, B, 3) body rates at steps 0..H (rotor and ctbr_loop
    models: from the state; ctbr: the measured rate at step 0, then its rate inputs). The task's ``predicted`` does
    the rest.
    """
    if isinstance(task, Track):
        task = make_task(task)
    p = x_pred[..., :3] + p0[None]
    R = quat_to_matrix(x_pred[..., 3:7])
    v = x_pred[..., 7:10]
    return task.predicted(np.asarray(gate_idx), p, R, v, omega)


def mpve_targets(rewards: torch.Tensor, v_last: torch.Tensor, gamma: float) -> torch.Tensor:
    """rewards (H, B), v_last (B,) = V(x_H) -> targets (H, B) for V(x_0..x_{H-1})."""
    H = rewards.shape[0]
    out = torch.empty_like(rewards)
    acc = v_last
    for t in reversed(range(H)):  # H = N - 1 is tiny (1..9)
        acc = rewards[t] + gamma * acc
        out[t] = acc
    return out


def rollout_predictions(task: Task, x_pred: np.ndarray, x0: np.ndarray, u_init: np.ndarray, omega0: np.ndarray,
                        gate_idx: np.ndarray, obs: np.ndarray, mpc_model: str, normalize) -> tuple[torch.Tensor,
                                                                                                 torch.Tensor]:
    """A rollout's MPC predictions as MPVE inputs: observations (N, T*B, obs_dim) (normalized by ``normalize``;
    the real observation at t = 0) and predicted rewards (N-1, T*B).

    x_pred (T, N, B, nx) predicted states; x0 (T, B, nx); u_init (T, N, B, nu) the warm starts; omega0 (T, B, 3)
    the body rates at t (ctbr states have none: rates along the prediction are the commanded ones); gate_idx (T, B);
    obs (T, B, obs_dim) the normalized real observations.
    """
    T, N, B = x_pred.shape[:3]
    xp = x_pred.transpose(1, 0, 2, 3).reshape(N, T * B, -1).astype(np.float64)
    p0 = x0[..., :3].reshape(T * B, 3).astype(np.float64)
    if rate_is_state(mpc_model):
        omega = xp[..., 10:13]
    else:
        u = u_init.transpose(1, 0, 2, 3).reshape(N, T * B, -1)
        omega = np.concatenate([omega0.reshape(1, T * B, 3), u[: N - 1, :, 1:4]], axis=0)
    o, rew = predicted_obs_and_rewards(task, xp, p0, gate_idx.reshape(T * B), omega)
    obs_n = normalize(o)
    obs_n[0] = obs.reshape(T * B, -1)  # the real observation at t = 0
    return torch.as_tensor(obs_n), torch.as_tensor(rew, dtype=torch.float32)


def mpve_pairs(value, m_obs: torch.Tensor, m_rew: torch.Tensor, gamma: float) -> tuple[torch.Tensor, torch.Tensor]:
    """What the critic's MPVE loss compares: V(o_k) of the predicted observations (H*M,) and their k-step model
    targets (``mpve_targets``, no gradient through them). m_obs (H+1, M, obs_dim), m_rew (H, M); ``value`` maps
    (M', obs_dim) -> (M',). The trainer applies its own value loss to the pair."""
    H, M = m_rew.shape
    with torch.no_grad():
        y = mpve_targets(m_rew, value(m_obs[H]), gamma)
    return value(m_obs[:H].reshape(H * M, -1)), y.reshape(H * M)
