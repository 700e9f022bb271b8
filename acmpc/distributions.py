"""The policy's action distribution over the normalized action a_n in [-1, 1]^4 (``acmpc.policy.ActionScale``).

Three choices (``TrainConfig.squash``), all with one state-independent log-std per action axis:

- ``tanh`` (default): a squashed Gaussian. z ~ N(loc, sigma), the world receives a_n = tanh(z). The density of
  what the world receives is ``log N(z; loc, sigma) - sum log(1 - tanh(z)^2)`` (change of variables). An action
  at a bound (full thrust) is reached by a large loc whatever sigma is, so PPO has no reason to shrink sigma
  there. The AC-MLP actor's loc is the MLP output; the AC-MPC actor's loc is atanh of the MPC's action (clamped
  to 1 - 1e-3 of the bound), so the deterministic action tanh(loc) is still the MPC's own output.
- ``clip``: a Gaussian over a_n, clipped to [-1, 1] by the world (Stable-Baselines3's default). The AC-MLP loc is
  the raw MLP output. The log-prob is that of the unclipped sample (the world receives a point mass at a bound).
- ``tanh_mean``: the previous default: a Gaussian around tanh(MLP output) (or the MPC action), clipped by the
  world. Reaching a bound reliably needs a small sigma, so exploration collapses on racing tasks
  (docs/training.md, "Why the trainer stalled").

The PPO ratio only needs ``log N(z; loc, sigma)``: the tanh Jacobian depends on the stored z alone and cancels.
The rollout therefore stores z (the pre-squash sample), never atanh of a saturated action.
"""

from __future__ import annotations

import math

import torch
from torch.distributions import Normal

SQUASHES = ("tanh", "clip", "tanh_mean")
LOC_EDGE = 1.0 - 1e-3  # |a_n| at which an MPC action is mapped back through atanh (atanh = 3.8)
_LOG_2PI_E_HALF = 0.5 * math.log(2.0 * math.pi * math.e)


class ActionDistribution:
    """Batched distribution: ``loc`` (B, 4) pre-squash location, ``log_std`` (4,)."""

    def __init__(self, squash: str, loc: torch.Tensor, log_std: torch.Tensor):
        if squash not in SQUASHES:
            raise ValueError(f"squash must be one of {SQUASHES}, got {squash!r}")
        self.squash = squash
        self.base = Normal(loc, log_std.exp().expand_as(loc), validate_args=False)

    def sample(self) -> torch.Tensor:
        """z (B, 4): the pre-squash sample (what the rollout stores)."""
        return self.base.sample()

    def log_prob(self, z: torch.Tensor) -> torch.Tensor:
        """(B,) log-density of z under the base Gaussian (what the PPO ratio uses)."""
        return self.base.log_prob(z).sum(-1)

    def entropy(self) -> torch.Tensor:
        """(B,) closed-form entropy of the base Gaussian, sum over axes: sum(0.5 log(2 pi e) + log sigma)."""
        return self.base.entropy().sum(-1)

    def to_world(self, z: torch.Tensor) -> torch.Tensor:
        """Normalized action the world receives for a sample z (B, 4)."""
        return squash_action(self.squash, z)

    def world_log_prob(self, z: torch.Tensor) -> torch.Tensor:
        """(B,) log-density of the action the world receives, ``to_world(z)``, for interior actions."""
        lp = self.log_prob(z)
        if self.squash == "tanh":  # log |d tanh / dz| = log(1 - tanh^2) = 2 (log 2 - z - softplus(-2 z))
            lp = lp - (2.0 * (math.log(2.0) - z - torch.nn.functional.softplus(-2.0 * z))).sum(-1)
        return lp


def squash_action(squash: str, z: torch.Tensor) -> torch.Tensor:
    """Pre-squash sample/location -> normalized action in [-1, 1]."""
    return torch.tanh(z) if squash == "tanh" else z.clamp(-1.0, 1.0)


def loc_from_action(squash: str, a_norm: torch.Tensor) -> torch.Tensor:
    """Pre-squash location whose deterministic action is a_norm (B, 4) (used for the MPC's bounded action)."""
    if squash == "tanh":
        return torch.atanh(a_norm.clamp(-LOC_EDGE, LOC_EDGE))
    return a_norm


def gaussian_entropy_per_axis(log_std: torch.Tensor) -> torch.Tensor:
    """Closed-form entropy of N(., exp(log_std)) per axis (4,)."""
    return _LOG_2PI_E_HALF + log_std
