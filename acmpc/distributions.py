"""The policy's action distribution over the normalized action a_n in [-1, 1]^4 (``acmpc.policy.ActionScale``).

Three choices (``TrainConfig.squash``; unset: ``clip`` for AC-MPC, ``tanh`` for AC-MLP), all with one
state-independent log-std per action axis:

- ``tanh``: a squashed Gaussian. z ~ N(loc, sigma), the world receives a_n = tanh(z). The density of
  what the world receives is ``log N(z; loc, sigma) - sum log(1 - tanh(z)^2)`` (change of variables). An action
  at a bound (full thrust) is reached by a large loc whatever sigma is, so PPO has no reason to shrink sigma
  there. The AC-MLP actor's loc is the MLP output; the AC-MPC actor's loc is atanh of the MPC's action (clamped
  to 1 - 1e-3 of the bound), so the deterministic action tanh(loc) is still the MPC's own output; but an MPC
  action moving onto its box bound then moves loc by many sigma and blows up the PPO ratio (docs/training.md).
- ``clip``: a Gaussian over a_n, clipped to [-1, 1] by the world (Stable-Baselines3's default; for AC-MPC the
  paper's Gaussian around the MPC's action). The AC-MLP loc is the raw MLP output, the AC-MPC loc the MPC's
  action. The log-prob is that of the unclipped sample (the world receives a point mass at a bound).
- ``tanh_clip``: a Gaussian squashed to +-HEADROOM (1.1) and clipped by the world: a_n = clip(1.1 tanh(z)).
  Like ``tanh``, the noise shrinks towards a bound (the world receives the bound for about half of the samples
  around a location at it, the rest within ~0.1), but a bound is the finite location atanh(1 / 1.1), so the
  location moves at most 5.2 times as fast as the action (tanh: up to ~500 times).
- ``tanh_mean``: a Gaussian around tanh(MLP output) (or the MPC action), clipped by the
  world. Reaching a bound reliably needs a small sigma, so exploration collapses on racing tasks
  (docs/training.md, "The action distribution").

The PPO ratio only needs ``log N(z; loc, sigma)``: the tanh Jacobian depends on the stored z alone and cancels.
The rollout therefore stores z (the pre-squash sample), never atanh of a saturated action.
"""

from __future__ import annotations

import math

import torch
from torch.distributions import Normal

SQUASHES = ("tanh", "clip", "tanh_mean", "tanh_clip")
LOC_EDGE = 1.0 - 1e-3  # |a_n| at which an MPC action is mapped back through atanh (atanh = 3.8)
# tanh_clip's squash reaches +-HEADROOM: a bound is a finite location (atanh(1 / 1.1) = 1.52), where the
# location's slope in the action is at most 1 / (HEADROOM (1 - HEADROOM^-2)) = 5.2 (tanh near a bound: ~500)
HEADROOM = 1.1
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
        if self.squash in ("tanh", "tanh_clip"):  # log |d tanh / dz| = log(1 - tanh^2) = 2 (log 2 - z - softplus(-2 z))
            lp = lp - (2.0 * (math.log(2.0) - z - torch.nn.functional.softplus(-2.0 * z))).sum(-1)
        if self.squash == "tanh_clip":
            lp = lp - z.shape[-1] * math.log(HEADROOM)
        return lp


def squash_action(squash: str, z: torch.Tensor) -> torch.Tensor:
    """Pre-squash sample/location -> normalized action in [-1, 1]."""
    if squash == "tanh":
        return torch.tanh(z)
    if squash == "tanh_clip":
        return (HEADROOM * torch.tanh(z)).clamp(-1.0, 1.0)
    return z.clamp(-1.0, 1.0)


def loc_from_action(squash: str, a_norm: torch.Tensor) -> torch.Tensor:
    """Pre-squash location whose deterministic action is a_norm (B, 4) (used for the MPC's bounded action)."""
    if squash == "tanh":
        return torch.atanh(a_norm.clamp(-LOC_EDGE, LOC_EDGE))
    if squash == "tanh_clip":  # |a_norm| <= 1 < HEADROOM: finite, and squash_action maps it back exactly
        return torch.atanh(a_norm.clamp(-1.0, 1.0) / HEADROOM)
    return a_norm


def gaussian_entropy_per_axis(log_std: torch.Tensor) -> torch.Tensor:
    """Closed-form entropy of N(., exp(log_std)) per axis (4,)."""
    return _LOG_2PI_E_HALF + log_std
