"""The one controller contract: what eval, study, replay, view and fly call, for every controller.

A controller is built once, then ``reset(world, num)`` at the start of each batch of ``num`` episodes (or of a
flight's race phase, ``num = 1``) and ``act(states, active) -> (num, 4)`` once per control period. Its action is
the world's action ``[c (m/s^2, mass-normalized collective), wx, wy, wz (rad/s, body FLU)]`` (physical units,
``docs/conventions.md``).

- ``ControlWorld``: what a controller flies in (track, task, drone, control period, action bounds); the eval
  harness builds it from its env (``ControlWorld.of_env``), flight from the vehicle's drone and track
  (``ControlWorld.for_vehicle``).
- ``ControlStates``: what it measures each period, batched: state ``x`` (B, 13) [p, q (wxyz), v (world),
  omega (body FLU)], ``t`` (B,) s since the episode started, ``stage`` (B,) the task stage (racing: the absolute
  target gate index). The harness fills it from the env (``ControlStates.of_env``: its measured state, step
  count and gate counter), flight from the vehicle estimate (``ControlStates.of_vehicle``) with its own gate
  counter (``Task.advance``); the same object then gives the same actions for the same states.
- ``Controller``: the protocol. ``inputs`` declares which fields of the states it reads (a subset of
  :data:`INPUTS`; "obs" = the task observation of p, q, v, omega and stage), ``control_dt`` the control period (s)
  it was built for (None: any), ``failures`` the solver failures on active drones since ``reset``.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol, runtime_checkable

import numpy as np

from quadrace.action_map import ActionMap
from quadrace.drone import DroneParams
from quadrace.rotations import quat_to_matrix
from quadrace.tasks import Task, make_task
from quadrace.track import Track

INPUTS = ("p", "q", "v", "omega", "t", "stage", "obs")


@dataclasses.dataclass(frozen=True)
class ControlWorld:
    """What a controller flies in: ``track``, its ``task``, the ``drone``, the control period ``control_dt`` (s) and
    the world's ``action_map`` (action bounds low / high (4,) and the hover command, physical units)."""

    track: Track
    task: Task
    drone: DroneParams
    control_dt: float
    action_map: ActionMap

    @classmethod
    def of_env(cls, env) -> ControlWorld:
        """The world of a ``quadrace.env.QuadRaceVectorEnv`` (its task, drone, period and action bounds)."""
        return cls(env.track, env.task, env.drone, float(env.sim.control_dt), env.action_map)

    @classmethod
    def for_vehicle(cls, drone: DroneParams, track: Track, control_dt: float = 0.02) -> ControlWorld:
        """A flight's world: the drone's own action bounds ([0, accel_max] and +- rate_limits, as the env's
        default), the track's task with its default weights."""
        rates = np.asarray(drone.rate_limits, dtype=float)
        low = np.array([0.0, *(-rates)], dtype=np.float64)
        high = np.array([drone.accel_max, *rates], dtype=np.float64)
        amap = ActionMap(low, high, np.array([drone.gravity, 0.0, 0.0, 0.0]))
        return cls(track, make_task(track), drone, float(control_dt), amap)

    @property
    def obs_dim(self) -> int:
        return int(self.task.obs_dim)

    def observation(self, states: ControlStates) -> np.ndarray:
        """(B, obs_dim) float32: the task's observation of ``states`` (the env's ``_observe`` arithmetic)."""
        return self.task.observation(states.stage, states.p, quat_to_matrix(states.q), states.v, states.omega)


@dataclasses.dataclass(frozen=True)
class ControlStates:
    """B drones' measurements at one control step: ``x`` (B, 13) float64 [p (m, world), q (wxyz, body -> world),
    v (m/s, world), omega (rad/s, body FLU)], ``t`` (B,) float64 s since the episode started, ``stage`` (B,) int64
    task stage (racing: absolute target gate index, laps included)."""

    x: np.ndarray
    t: np.ndarray
    stage: np.ndarray

    def __post_init__(self) -> None:
        B = self.x.shape[0]
        if self.x.shape != (B, 13) or self.t.shape != (B,) or self.stage.shape != (B,):
            raise ValueError(f"states need x (B, 13), t (B,), stage (B,), got {self.x.shape}, {self.t.shape}, "
                             f"{self.stage.shape}")

    def __len__(self) -> int:
        return self.x.shape[0]

    @property
    def p(self) -> np.ndarray:
        return self.x[:, 0:3]

    @property
    def q(self) -> np.ndarray:
        return self.x[:, 3:7]

    @property
    def v(self) -> np.ndarray:
        return self.x[:, 7:10]

    @property
    def omega(self) -> np.ndarray:
        return self.x[:, 10:13]

    @classmethod
    def of_env(cls, env) -> ControlStates:
        """What the env's drones measure now: ``env.mpc_state()`` (noisy when observation noise is on, as the
        observation), episode time ``env.steps * control_dt``, stage ``env.gate_idx``."""
        return cls(env.mpc_state(), env.steps * env.sim.control_dt, env.gate_idx.copy())

    @classmethod
    def of_vehicle(cls, p: np.ndarray, q: np.ndarray, v: np.ndarray, omega: np.ndarray, t: float,
                   stage: int) -> ControlStates:
        """One vehicle (B = 1): p, q, v, omega (3,) / (4,) in the frames above, ``t`` s since its episode started."""
        x = np.concatenate([p, q, v, omega]).astype(np.float64)[None]
        return cls(x, np.array([float(t)]), np.array([int(stage)], dtype=np.int64))

    def row(self, i: int) -> ControlStates:
        """Drone ``i`` alone (B = 1)."""
        return ControlStates(self.x[i:i + 1].copy(), self.t[i:i + 1].copy(), self.stage[i:i + 1].copy())


@runtime_checkable
class Controller(Protocol):
    """``reset(world, num)`` before an episode batch; ``act(states (num,), active (num,) bool | None) -> (num, 4)``
    physical [c, wx, wy, wz]; ``active`` None = all drones (inactive drones' actions are not flown).
    Optional: ``describe() -> dict``, what an evaluation summary records about the controller (its settings, its
    file; key "run": the name the summary gives the run when no run folder flew)."""

    name: str
    failures: int
    control_dt: float | None
    inputs: tuple[str, ...]

    def reset(self, world: ControlWorld, num: int) -> None: ...

    def act(self, states: ControlStates, active: np.ndarray | None = None) -> np.ndarray: ...


def check_controller(controller, world: ControlWorld) -> None:
    """Refuse, before it flies, a controller that does not keep the contract in ``world`` (ConfigError naming the
    controller and what is wrong): a missing member, an ``inputs`` entry outside :data:`INPUTS`, or a
    ``control_dt`` other than the world's period (an AC-MPC's model step is its training env's period)."""
    from quadrace import ConfigError

    name = getattr(controller, "name", type(controller).__name__)
    missing = [m for m in ("name", "failures", "control_dt", "inputs", "reset", "act") if not hasattr(controller, m)]
    if missing:
        raise ConfigError(f"controller {name!r} lacks {', '.join(missing)} of the controller contract "
                          "(quadrace.controller.Controller)")
    unknown = [i for i in controller.inputs if i not in INPUTS]
    if unknown:
        raise ConfigError(f"controller {name!r} declares inputs {unknown} the states do not have (known: "
                          f"{', '.join(INPUTS)})")
    dt = controller.control_dt
    if dt is not None and abs(float(dt) - world.control_dt) > 1e-9:
        raise ConfigError(f"controller {name!r} was built for a {dt} s control period; this world steps every "
                          f"{world.control_dt} s")


def all_active(states: ControlStates, active: np.ndarray | None) -> np.ndarray:
    """(B,) bool: ``active``, or every drone when None."""
    return np.ones(len(states), dtype=bool) if active is None else np.asarray(active, dtype=bool)
