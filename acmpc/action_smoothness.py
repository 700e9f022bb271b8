"""Temporal action smoothness in the actor loss: the temporal term of CAPS (Mysore et al., "Regularizing Action
Policies for Smooth Control with Reinforcement Learning", ICRA 2021).

    L_T = mean over pairs (t, t+1) of one drone's episode of  sum_k (mu_k(o_t) - mu_k(o_t+1))^2

mu is the policy's deterministic action, normalized to [-1, 1] (``ActorOutput.mean``: the MPC's first input for
AC-MPC, differentiated through the solver like the PPO loss). Why a loss and not only the reward's action-rate
penalty (``EnvConfig.action_rate_penalty``): that penalty sees the *sampled* actions, whose step-to-step change is
dominated by the exploration noise (E|a_t - a_t-1|^2 = |mu_t - mu_t-1|^2 + sigma_t^2 + sigma_t-1^2 per axis), so
a weight large enough to matter for the mean's jitter mostly rewards a smaller sigma: on the circle transfer
recipe, weight 1 took the policy entropy from 0.81 to -2.7 in 35 iterations while the return stayed at its
starting -15 (docs/training.md). L_T acts on the mean only and leaves exploration to PPO.
"""

from __future__ import annotations

import numpy as np
import torch


def next_step_index(dones: np.ndarray) -> np.ndarray:
    """dones (T, B) of a rollout -> (T * B,) int64: for each flattened sample t * B + b the index of the same
    drone's next sample (t + 1) * B + b, or -1 where there is none (t = T - 1, or the episode ended at t)."""
    T, B = dones.shape
    nxt = np.arange(T * B, dtype=np.int64).reshape(T, B) + B
    nxt[-1] = -1
    nxt[np.asarray(dones, dtype=bool)] = -1
    return nxt.reshape(T * B)


def temporal_loss(mean: torch.Tensor, mean_next: torch.Tensor) -> torch.Tensor:
    """mean, mean_next (M, nu) -> scalar: mean over the M pairs of the squared action change (0 for M = 0)."""
    if mean.shape[0] == 0:
        return mean.sum() * 0.0
    return ((mean - mean_next) ** 2).sum(dim=1).mean()
