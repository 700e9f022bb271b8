"""One PPO iteration's data: the time-major rollout buffers, episode statistics and GAE (pure numpy)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class Rollout:
    """Time-major buffers (T, B, ...) of one iteration."""

    obs: np.ndarray
    x0: np.ndarray
    actions: np.ndarray
    logp: np.ndarray
    values: np.ndarray
    rewards: np.ndarray
    dones: np.ndarray
    u_init: np.ndarray | None = None  # (T, N, B, nu) warm starts used in the rollout
    x_pred: np.ndarray | None = None  # (T, N, B, nx) MPC predictions (for MPVE)
    gate_idx: np.ndarray | None = None  # (T, B)
    omega0: np.ndarray | None = None  # (T, B, 3)

    @classmethod
    def allocate(cls, T: int, B: int, obs_dim: int, nx: int, mpc: tuple[int, int] | None = None,
                 mpve: bool = False) -> Rollout:
        """Zeroed buffers; ``mpc`` = (horizon N, nu) adds the warm starts, ``mpve`` the predictions."""
        f32 = np.float32
        buf = cls(obs=np.zeros((T, B, obs_dim), f32), x0=np.zeros((T, B, nx), f32), actions=np.zeros((T, B, 4), f32),
                  logp=np.zeros((T, B), f32), values=np.zeros((T, B), f32), rewards=np.zeros((T, B), f32),
                  dones=np.zeros((T, B), f32))
        if mpc is not None:
            N, nu = mpc
            buf.u_init = np.zeros((T, N, B, nu), f32)
            if mpve:
                buf.x_pred = np.zeros((T, N, B, nx), f32)
                buf.gate_idx = np.zeros((T, B), np.int64)
                buf.omega0 = np.zeros((T, B, 3), f32)
        return buf


@dataclass
class EpisodeStats:
    returns: list[float] = field(default_factory=list)
    success: list[float] = field(default_factory=list)
    lap_times: list[float] = field(default_factory=list)
    gates: list[float] = field(default_factory=list)
    lengths: list[float] = field(default_factory=list)

    def add(self, info: dict[str, Any]) -> None:
        """Returns over all episodes; success, gates and lengths over real starts (not curriculum starts)."""
        self.returns += info["episode_return"][info["episode_end"]].tolist()
        mask = info["episode_end"] & (info["start_gate"] == 0)
        self.success += info["success"][mask].astype(float).tolist()
        self.gates += info["gates_passed"][mask].astype(float).tolist()
        self.lengths += info["episode_length"][mask].astype(float).tolist()
        self.lap_times += info["lap_time"][mask & info["success"]].tolist()

    @classmethod
    def merged(cls, parts: list[EpisodeStats]) -> EpisodeStats:
        """The statistics of several ranks' episodes as one (rank order)."""
        out = cls()
        for p in parts:
            for f in ("returns", "success", "lap_times", "gates", "lengths"):
                getattr(out, f).extend(getattr(p, f))
        return out

    def summary(self) -> dict[str, float]:
        def mean(x: list[float]) -> float:
            return float(np.mean(x)) if x else float("nan")

        return {"episodes": float(len(self.returns)), "return": mean(self.returns), "success_rate": mean(self.success),
                "lap_time": mean(self.lap_times), "gates_passed": mean(self.gates), "ep_length": mean(self.lengths)}


def compute_gae(rewards: np.ndarray, values: np.ndarray, dones: np.ndarray, last_value: np.ndarray,
                gamma: float, lam: float) -> tuple[np.ndarray, np.ndarray]:
    """Generalized advantage estimation.

    rewards, values, dones (T, B): ``dones[t]`` = the episode ended at step t (terminated or truncated; truncated
    rewards already include gamma * V(final_obs)). last_value (B,) = V(obs after the last step).
    Returns advantages and returns (T, B).
    """
    T = rewards.shape[0]
    adv = np.zeros_like(rewards)
    last = np.zeros_like(last_value)
    for t in reversed(range(T)):  # a loop over time is inherent to GAE (T = 250), batched over drones
        next_value = last_value if t == T - 1 else values[t + 1]
        nonterminal = 1.0 - dones[t]
        delta = rewards[t] + gamma * next_value * nonterminal - values[t]
        last = delta + gamma * lam * nonterminal * last
        adv[t] = last
    return adv, adv + values
