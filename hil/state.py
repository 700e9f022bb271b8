"""One vehicle's state as flight code sees it (our frames: world ENU, body FLU; SI units)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class VehicleState:
    """Single-vehicle state at time ``t`` (s, on the clock of whoever measured it).

    p (3) m world ENU; q (4) wxyz body FLU -> world ENU; v (3) m/s world; omega (3) rad/s body FLU.
    """

    t: float
    p: np.ndarray
    q: np.ndarray
    v: np.ndarray
    omega: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def finite(self) -> bool:
        return bool(np.all(np.isfinite(np.concatenate([self.p, self.q, self.v, self.omega, [self.t]]))))

    @staticmethod
    def from_sim(sim_state: object, t: float, i: int = 0) -> VehicleState:
        """Drone ``i`` of a ``quadrace.sim.SimState`` (batched arrays)."""
        s = sim_state
        return VehicleState(t=t, p=s.p[i].copy(), q=s.q[i].copy(), v=s.v[i].copy(), omega=s.omega[i].copy())
