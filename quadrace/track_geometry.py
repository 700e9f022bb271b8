"""A validated race track in memory: gate frames (position, rotation, opening, bar), start, world box, laps; gate
corners and the pass test. The file format (YAML schema, validation, loading) is ``quadrace.track``.

A gate frame has its origin at the opening's centre and +x along the pass direction (docs/conventions.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Track:
    """A validated track. Gate arrays are (G, ...) in flying order; ``G = 0`` for hover."""

    name: str
    task: str
    gate_pos: np.ndarray  # (G, 3) m, world
    gate_rot: np.ndarray  # (G, 3, 3) columns = gate x (pass direction), y, z axes in world
    gate_size: np.ndarray  # (G,) m, free opening side
    gate_bar: np.ndarray  # (G,) m, bar width
    start_pos: np.ndarray  # (3,) m
    start_yaw: float  # rad
    box_min: np.ndarray  # (3,) m
    box_max: np.ndarray  # (3,) m
    laps: int = 1
    time_limit: float = 20.0  # s
    target: np.ndarray = field(default_factory=lambda: np.zeros(3))  # hover target, m
    source: str = "<memory>"

    @property
    def gates(self) -> np.ndarray:
        return self.gate_pos

    @property
    def num_gates(self) -> int:
        return int(self.gate_pos.shape[0])

    @property
    def total_gates(self) -> int:
        """Gates to pass to finish: gates x laps."""
        return self.num_gates * self.laps

    def gate_corners(self) -> np.ndarray:
        """(G, 4, 3) world corners of each free opening: (+y+z, -y+z, -y-z, +y-z) in gate axes."""
        h = 0.5 * self.gate_size[:, None]
        local = np.array([[0, 1, 1], [0, -1, 1], [0, -1, -1], [0, 1, -1]], dtype=float)[None] * h[..., None]
        return self.gate_pos[:, None, :] + np.einsum("gij,gkj->gki", self.gate_rot, local)

    def _plane_hit(self, gate_idx: np.ndarray, p_prev: np.ndarray, p: np.ndarray):
        """(forward (B,), hit point in gate axes (B, 3), half opening (B,)) of the segment p_prev -> p."""
        g = np.asarray(gate_idx) % max(self.num_gates, 1)
        c, R, half = self.gate_pos[g], self.gate_rot[g], 0.5 * self.gate_size[g]
        a = np.einsum("...ji,...j->...i", R, p_prev - c)  # previous position in gate axes
        b = np.einsum("...ji,...j->...i", R, p - c)
        forward = (a[..., 0] < 0.0) & (b[..., 0] >= 0.0)
        s = np.where(forward, -a[..., 0] / np.where(forward, b[..., 0] - a[..., 0], 1.0), 0.0)
        return forward, a + s[..., None] * (b - a), half

    def crossed(self, gate_idx: np.ndarray, p_prev: np.ndarray, p: np.ndarray) -> np.ndarray:
        """Did the segment p_prev -> p (B, 3) pass gate ``gate_idx % G`` (B,) inside its opening, forward?

        Batched over drones; also works on (T, B, 3) predicted trajectories with (B,) or (T, B) indices.
        """
        forward, hit, half = self._plane_hit(gate_idx, p_prev, p)
        inside = (np.abs(hit[..., 1]) <= half) & (np.abs(hit[..., 2]) <= half)
        return forward & inside

    def crossing_clearance(self, gate_idx: np.ndarray, p_prev: np.ndarray, p: np.ndarray) -> np.ndarray:
        """(B,) m: for a segment p_prev -> p (B, 3) that crosses gate ``gate_idx % G``'s plane forward, the distance
        of the crossing point to the nearest edge of the free opening (half side - max(|y|, |z|) in gate axes;
        negative outside it); NaN where it does not cross forward. The drone's centre needs more than its own half
        size (0.14 m for the 4s) of it to clear the frame."""
        forward, hit, half = self._plane_hit(gate_idx, p_prev, p)
        clear = half - np.maximum(np.abs(hit[..., 1]), np.abs(hit[..., 2]))
        return np.where(forward, clear, np.nan)
