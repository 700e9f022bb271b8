"""Running mean/std observation normalization (parallel Welford update), saved with checkpoints."""

from __future__ import annotations

import numpy as np


class RunningMeanStd:
    def __init__(self, shape: tuple[int, ...], clip: float = 10.0, eps: float = 1e-8):
        self.mean = np.zeros(shape, dtype=np.float64)
        self.var = np.ones(shape, dtype=np.float64)
        self.count = 1e-4
        self.clip, self.eps = clip, eps

    def update(self, x: np.ndarray) -> None:
        """x (B, *shape)."""
        self.update_moments(x.mean(axis=0), x.var(axis=0), x.shape[0])

    def update_moments(self, b_mean: np.ndarray, b_var: np.ndarray, b_count: float) -> None:
        """Fold in a batch given by its mean, (population) variance and count (``acmpc.distributed`` merges the
        ranks' batches into one this way)."""
        delta = b_mean - self.mean
        total = self.count + b_count
        self.mean = self.mean + delta * b_count / total
        m2 = self.var * self.count + b_var * b_count + delta**2 * self.count * b_count / total
        self.var = m2 / total
        self.count = total

    def normalize(self, x: np.ndarray) -> np.ndarray:
        return np.clip((x - self.mean) / np.sqrt(self.var + self.eps), -self.clip, self.clip).astype(np.float32)

    def state_dict(self) -> dict:
        return {"mean": self.mean.copy(), "var": self.var.copy(), "count": self.count, "clip": self.clip}

    def load_state_dict(self, d: dict) -> None:
        self.mean, self.var, self.count, self.clip = np.array(d["mean"]), np.array(d["var"]), d["count"], d["clip"]
