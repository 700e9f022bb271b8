"""The model-based baselines' control step, shared by the evaluation harness (``acmpc.controllers``) and the
flight runtime (``hil.policy_runner``): the tracking MPC, optionally with the L1 element on its thrust.

``L1MPC(reference, drone, batch, control_dt, settings, l1)``; ``act(state (B, 13) [p, q, v, omega], t (B,) s on
the reference clock, rows (B,) bool | None) -> (actions (B, 4) [c, wx, wy, wz], failed solves this step)``.
``l1=None`` is the plain tracking MPC ("mpc"). The L1 element adapts on the newest measurement before the MPC
plans (mode B feeds its unmatched estimate into that plan), then corrects the MPC's collective thrust.
"""

from __future__ import annotations

import numpy as np

from acmpc.baselines.l1_adaptive import L1Adaptive, L1Settings
from acmpc.baselines.reference import Reference
from acmpc.baselines.tracking_mpc import TrackingMPC, TrackingSettings
from quadrace.drone import DroneParams
from quadrace.rotations import quat_to_matrix


class L1MPC:
    def __init__(self, reference: Reference, drone: DroneParams, batch: int, control_dt: float,
                 settings: TrackingSettings | None = None, l1: L1Settings | None = None):
        self.mpc = TrackingMPC(reference, drone, batch, control_dt, settings)
        self.l1 = None if l1 is None else L1Adaptive(batch, control_dt, drone.accel_max, drone.gravity, l1)

    def reset(self) -> None:
        self.mpc.reset()
        if self.l1 is not None:
            self.l1.reset()

    def act(self, state: np.ndarray, t: np.ndarray, rows: np.ndarray | None = None) -> tuple[np.ndarray, int]:
        accel = None
        if self.l1 is not None:
            self.l1.update(state[:, 7:10], quat_to_matrix(state[:, 3:7]))
            accel = self.l1.unmatched_accel()
        before = self.mpc.stats["failed"]
        a = self.mpc.act(state, t, accel, rows=rows, thrust_map=None if self.l1 is None else self.l1.compensate)
        return a, self.mpc.stats["failed"] - before
