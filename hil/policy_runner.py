"""What flies in the race phase: a built-in controller or an exported policy behind one ``act(state)`` call."""

from __future__ import annotations

import numpy as np

from hil.controllers import GateFollower, PositionController
from hil.state import VehicleState
from quadrace import ConfigError
from quadrace.drone import DroneParams
from quadrace.rotations import quat_to_matrix
from quadrace.tasks import make_task
from quadrace.track import Track


class ReferenceTracker:
    """``reference:PATH`` (tracking MPC) or ``reference:PATH:l1`` (L1-MPC): the model-based baselines of
    ``acmpc.baselines`` (``L1MPC``) on one vehicle; the reference clock starts at the first state of the policy
    phase. ``ok`` is False after a failed MPC solve (the safety monitor's ``solver_ok``). ``tracking``: the tracking
    MPC's ``TrackingSettings`` (None: its defaults)."""

    def __init__(self, spec: str, drone: DroneParams, track: Track, control_dt: float = 0.02, tracking=None):
        from acmpc.baselines.l1_adaptive import L1Settings
        from acmpc.baselines.l1_mpc import L1MPC
        from acmpc.baselines.reference import Reference

        rest = spec[len("reference:"):]
        use_l1 = rest.endswith(":l1")
        path = rest[:-3] if use_l1 else rest
        self.ref = Reference.load(path)
        self.ref.check_matches(track, drone, source=path)
        self.ctl = L1MPC(self.ref, drone, 1, control_dt, tracking, l1=L1Settings() if use_l1 else None)
        self.mpc = self.ctl.mpc
        self.t0: float | None = None
        self.ok = True

    def reset(self) -> None:
        self.ctl.reset()
        self.t0, self.ok = None, True

    def act(self, s: VehicleState) -> np.ndarray:
        if self.t0 is None:
            self.t0 = s.t
        x = np.concatenate([s.p, s.q, s.v, s.omega])[None]
        a, failed = self.ctl.act(x, np.array([s.t - self.t0]))
        self.ok = failed == 0
        return a[0]


class PolicyRunner:
    """Uniform ``act(state) -> [c, wx, wy, wz]`` over built-in controllers and exported policies.

    Keeps the racing target-gate counter the observation needs (advanced with ``Track.crossed``). ``last`` is the
    exported policy's last ``PolicyOutput`` (its MPC failure flag feeds the safety monitor: ``solver_ok``)."""

    def __init__(self, spec: str, drone: DroneParams, track: Track, tracking=None):
        """``tracking``: TrackingSettings for a ``reference:`` spec (refused with any other spec)."""
        from hil.shipped import resolve

        spec = resolve(spec)  # a shipped policy's name -> its file
        if tracking is not None and not spec.startswith("reference:"):
            raise ConfigError(f"{spec}: tracking-MPC settings are for --controller mpc|l1mpc")
        self.spec, self.track, self.drone = spec, track, drone
        self.task = make_task(track)
        self.gate_idx = 0
        self._p_prev: np.ndarray | None = None
        self.exported = None
        self.last = None
        self._tracking = None
        if spec == "builtin:gates":
            self._gates = GateFollower(drone, track)
        elif spec == "builtin:hover":
            self._pos = PositionController(drone)
        elif spec.startswith("reference:"):
            self._tracking = ReferenceTracker(spec, drone, track, tracking=tracking)
        else:
            from hil.export import load_policy

            self.exported = load_policy(spec, expect_drone=drone)
            if self.exported.manifest["task"] != track.task:
                raise ConfigError(f"{spec}: policy task {self.exported.manifest['task']!r} does not match track "
                                  f"{track.name!r} ({track.task})")

    def act(self, s: VehicleState) -> np.ndarray:
        if self._p_prev is not None and bool(self.task.advance(np.array([self.gate_idx]), self._p_prev[None],
                                                               s.p[None])[0]):
            self.gate_idx += 1
        self._p_prev = s.p.copy()
        if self.spec == "builtin:gates":
            return self._gates.act(s)
        if self.spec == "builtin:hover":
            return self._pos.act(s, self.task.start_centre())
        if self._tracking is not None:
            return self._tracking.act(s)
        self.last = self.exported.step(self._observation(s), self._x0(s))
        return self.last.action

    @property
    def solver_ok(self) -> bool:
        if self._tracking is not None:
            return self._tracking.ok
        return self.last is None or not self.last.failed

    def reset(self) -> None:
        """Start of the policy phase: MPC warm start back to hover (as after an env reset), gate progress and
        counters cleared."""
        self.last = None
        self.gate_idx, self._p_prev = 0, None
        if self._tracking is not None:
            self._tracking.reset()
        if self.exported is not None:
            self.exported.reset()
            self.exported.reset_stats()

    @property
    def stats(self) -> dict[str, int]:
        if self._tracking is not None:
            return dict(self._tracking.mpc.stats)
        return dict(self.exported.stats) if self.exported is not None else {}

    def _observation(self, s: VehicleState) -> np.ndarray:
        R = quat_to_matrix(s.q)[None]
        return self.task.observation(np.array([self.gate_idx]), s.p[None], R, s.v[None], s.omega[None])[0]

    def _x0(self, s: VehicleState) -> np.ndarray:
        x = np.concatenate([s.p, s.q, s.v, s.omega])
        return x[: self.exported.nx]
