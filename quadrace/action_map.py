"""The normalized action space of outside learners and its map to the world's physical command.

Physical action (what the world steps, docs/conventions.md): [c, wx, wy, wz] = collective thrust acceleration
c (m/s^2) in [0, accel_max] and body rates (rad/s) in [-rate_max, rate_max] per axis.

Normalized action a_n in [-1, 1]^4, per axis piecewise linear around hover (RL libraries such as SB3 expect a
symmetric [-1, 1] box whose centre is a sensible command):

    a_n = 0   ->  hover: c = g (the drone's gravity), zero body rates
    a_n = +1  ->  the upper bound: c = accel_max, w = +rate_max
    a_n = -1  ->  the lower bound: c = 0, w = -rate_max
    per axis: x = (1 - a_n) hover + a_n high  for a_n >= 0,   x = (1 + a_n) hover - a_n low  for a_n < 0
    e.g. thrust of the 4s drone (g = 9.81, accel_max ~ 4.6 g): a_n = 0.5 -> c ~ 27.5 m/s^2, a_n = -0.5 -> 4.9

The thrust axis is asymmetric (g is not the middle of [0, accel_max]), hence two slopes; the rate axes are
symmetric, one slope. The interpolation form is exact at -1, 0 and +1 in floating point (no bound is missed by a
rounding ulp, so a_n = +-1 is never counted as clipped). Values outside [-1, 1] extrapolate linearly; the env
then clips them to the physical bounds and counts them as clipped, as it does for physical actions.

``acmpc.policy.ActionScale`` is the trainer's own map (the same mapping, torch side included); the trainer steps
the physical env and keeps it.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from quadrace import ConfigError

#: the action spaces an env offers: the world's physical units, or [-1, 1] with 0 = hover (this module)
ACTION_SPACES = ("physical", "normalized")


def check_action_space(name: str) -> str:
    if name not in ACTION_SPACES:
        raise ConfigError(f"action_space must be one of {ACTION_SPACES}, got {name!r}")
    return name


@dataclass(frozen=True)
class ActionMap:
    """Per-axis piecewise-linear map between a_n in [-1, 1]^4 and the physical [c (m/s^2), wx, wy, wz (rad/s)]."""

    low: np.ndarray  # (4,) physical lower bounds [0, -wx_max, -wy_max, -wz_max]
    high: np.ndarray  # (4,) physical upper bounds [accel_max, wx_max, wy_max, wz_max]
    hover: np.ndarray  # (4,) the physical action at a_n = 0: [g, 0, 0, 0]

    def __post_init__(self):
        if not np.all((self.low < self.hover) & (self.hover < self.high)):
            raise ConfigError(f"the action map needs low < hover < high per axis, got {self.low}, {self.hover}, "
                              f"{self.high}")

    @classmethod
    def for_env(cls, env) -> ActionMap:
        """The map of a ``quadrace.env.QuadRaceVectorEnv``'s bounds and hover command."""
        return cls(env.action_low.copy(), env.action_high.copy(), env.hover_action.copy())

    def to_physical(self, a_norm) -> np.ndarray:
        """(..., 4) normalized -> (..., 4) physical float64 (not clipped: non-finite stays non-finite)."""
        a = np.asarray(a_norm, dtype=np.float64)
        up = (1.0 - a) * self.hover + a * self.high
        down = (1.0 + a) * self.hover - a * self.low
        return np.where(a >= 0.0, up, down)

    def to_normalized(self, action) -> np.ndarray:
        """(..., 4) physical -> (..., 4) normalized float64 (the inverse of ``to_physical``)."""
        a = np.asarray(action, dtype=np.float64)
        d = a - self.hover
        return np.where(d >= 0.0, d / (self.high - self.hover), d / (self.hover - self.low))

    @staticmethod
    def space() -> gym.spaces.Box:
        """The single-drone normalized action space: Box [-1, 1]^4, float32."""
        return gym.spaces.Box(-1.0, 1.0, (4,), np.float32)
