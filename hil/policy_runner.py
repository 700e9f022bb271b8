"""What flies in the race phase: one controller of the one contract (``quadrace.controller``) on one vehicle.

``PolicyRunner`` is the flight's adapter: each ``VehicleState`` becomes one-vehicle ``ControlStates`` (the
estimate, the time since the race phase started, the racing gate counter) for the same controller objects the
evaluation harness flies: an export (``hil.exported_controller.ExportedController``, as ``eval --policy``), the
tracking MPC / L1-MPC (``acmpc.controllers.TrackingController``, as ``eval --controller mpc|l1mpc``), or a built-in
(``BuiltinController``)."""

from __future__ import annotations

import numpy as np

from hil.controllers import GateFollower, PositionController
from hil.exported_controller import ExportedController
from hil.exported_policy import PolicyOutput
from hil.state import VehicleState
from quadrace import ConfigError
from quadrace.controller import Controller, ControlStates, ControlWorld
from quadrace.drone import DroneParams
from quadrace.track import Track

BUILTINS = ("builtin:gates", "builtin:hover")


class BuiltinController:
    """``builtin:gates`` (``GateFollower``: the track's gates in order) or ``builtin:hover`` (``PositionController``
    holding the task's start centre) behind the contract, one vehicle (num = 1)."""

    inputs = ("p", "q", "v", "omega")
    control_dt = None  # gains in continuous time: any period

    def __init__(self, spec: str, drone: DroneParams, track: Track):
        if spec not in BUILTINS:
            raise ConfigError(f"unknown built-in controller {spec!r} ({', '.join(BUILTINS)})")
        self.name, self.drone, self.track = spec, drone, track
        self.failures = 0
        self._gates: GateFollower | None = None
        self._pos = PositionController(drone)
        self._target: np.ndarray | None = None

    def reset(self, world: ControlWorld, num: int) -> None:
        if num != 1:
            raise ConfigError(f"{self.name} flies one vehicle, not {num}")
        self._gates = GateFollower(self.drone, world.track) if self.name == "builtin:gates" else None
        self._target = world.task.start_centre()

    def act(self, states: ControlStates, active: np.ndarray | None = None) -> np.ndarray:
        x = states.x[0]
        s = VehicleState(t=float(states.t[0]), p=x[0:3], q=x[3:7], v=x[7:10], omega=x[10:13])
        if self._gates is not None:
            return self._gates.act(s)[None]
        return self._pos.act(s, self._target)[None]


def flight_controller(spec: str, drone: DroneParams, track: Track, tracking=None) -> Controller:
    """The contract object of a ``--policy`` value (resolved: ``hil.shipped.resolve``): ``builtin:gates`` /
    ``builtin:hover``, ``reference:PATH`` (tracking MPC) / ``reference:PATH:NAME`` (NAME: a controller of
    ``acmpc.controller_registry`` built from a reference, e.g. l1mpc; ``tracking``: the tracking MPC's
    ``TrackingSettings``, None: its defaults), else an export's file."""
    if tracking is not None and not spec.startswith("reference:"):
        raise ConfigError(f"{spec}: tracking-MPC settings are for --controller mpc|l1mpc")
    if spec in BUILTINS:
        return BuiltinController(spec, drone, track)
    if spec.startswith("reference:"):
        from acmpc.controller_registry import build_controller, controller_names

        path, _, name = spec[len("reference:"):].rpartition(":")
        if name not in controller_names("reference"):  # no NAME: the path's own last part
            path, name = spec[len("reference:"):], "mpc"
        return build_controller(name, reference=path, settings=tracking)[0]
    return ExportedController(spec, drone=drone)


class PolicyRunner:
    """Uniform ``act(state) -> [c, wx, wy, wz]`` (physical, body FLU rates) over one ``quadrace.controller``
    object on one vehicle.

    ``spec``: a ``--policy`` value (``flight_controller``) or a controller object (e.g. the one an evaluation
    scored). Keeps the racing target-gate counter the observation needs (advanced with ``Task.advance``) and the
    episode clock (``t`` = 0 at the first state after ``reset``). ``solver_ok``: the last step had no solver
    failure (the safety monitor's); ``last``: an export's last ``PolicyOutput``; ``exported``: its
    ``ExportedPolicy`` (None for other controllers). ``control_dt`` (s): the flight's control period."""

    def __init__(self, spec: str | Controller, drone: DroneParams, track: Track, tracking=None,
                 control_dt: float = 0.02):
        """``tracking``: TrackingSettings for a ``reference:`` spec (refused with any other spec)."""
        if isinstance(spec, str):
            from hil.shipped import resolve

            spec = resolve(spec)  # a shipped policy's name -> its file
            self.controller = flight_controller(spec, drone, track, tracking)
        else:
            if tracking is not None:
                raise ConfigError("tracking-MPC settings are for --controller mpc|l1mpc")
            self.controller = spec
            spec = str(getattr(spec, "path", spec.name))
        self.spec, self.track, self.drone = spec, track, drone
        self.world = ControlWorld.for_vehicle(drone, track, control_dt)
        self.task = self.world.task
        self.exported = self.controller.policy if isinstance(self.controller, ExportedController) else None
        if self.exported is not None and self.exported.manifest["task"] != track.task:
            raise ConfigError(f"{spec}: policy task {self.exported.manifest['task']!r} does not match track "
                              f"{track.name!r} ({track.task})")
        self.reset()

    def act(self, s: VehicleState) -> np.ndarray:
        """One control step on the estimate ``s`` -> (4,) [c (m/s^2), wx, wy, wz (rad/s)]."""
        if self._p_prev is not None and bool(self.task.advance(np.array([self.gate_idx]), self._p_prev[None],
                                                               s.p[None])[0]):
            self.gate_idx += 1
        self._p_prev = s.p.copy()
        if self._t0 is None:
            self._t0 = s.t
        before = self.controller.failures
        a = self.controller.act(ControlStates.of_vehicle(s.p, s.q, s.v, s.omega, s.t - self._t0, self.gate_idx))[0]
        self._ok = self.controller.failures == before
        if self.exported is not None:
            failed, converged, iters = self.controller.last
            self.last = PolicyOutput(a, failed=bool(failed[0]), converged=bool(converged[0]), iters=int(iters[0]))
        return a

    @property
    def solver_ok(self) -> bool:
        return self._ok

    def reset(self) -> None:
        """Start of the policy phase: the controller reset for one vehicle (an MPC warm start back to hover, as after
        an env reset), gate progress, clock and counters cleared."""
        self.last = None
        self.gate_idx, self._p_prev, self._t0, self._ok = 0, None, None, True
        self.controller.reset(self.world, 1)

    @property
    def stats(self) -> dict[str, int]:
        return dict(getattr(self.controller, "stats", {}))
