"""Drone parameters: one dataclass, loaded from ``assets/drones/*.yaml``, validated.

This is the single source of truth for the simulator (``quadrace.sim``), the MPC models (``acmpc.dynamics``)
and flight (``hil``). Units are SI; frames are body FLU (see docs/conventions.md).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from quadrace import ASSETS_DIR, ConfigError
from quadrace.yaml_files import read_yaml, resolve

AERO_MODELS = ("nominal", "realistic")
MAX_LATENCY = 0.1  # s, the longest command latency the simulator's delay line holds


@dataclass(frozen=True)
class AeroParams:
    """Coefficients of the ``realistic`` aerodynamic model (see docs/aero.md for the equations)."""

    drag_linear: np.ndarray = field(default_factory=lambda: np.array([0.26, 0.28, 0.42]))  # N/(m/s), body
    drag_quadratic: np.ndarray = field(default_factory=lambda: np.array([0.005, 0.005, 0.01]))  # N/(m/s)^2
    prop_diameter: float = 0.127  # m
    zero_thrust_advance_ratio: float = 0.8  # J0 (-)
    h_force_coeff: float = 2.0e-5  # N/(m/s)/(rad/s), the optional separate H-force (off in realistic)
    air_density: float = 1.204  # kg/m^3
    latency: float = 0.0  # s


@dataclass(frozen=True)
class DroneParams:
    """Physical parameters of one quadrotor (SI units, body FLU).

    Rotor order is PX4 quad-X: 0 front-right, 1 rear-left, 2 front-left, 3 rear-right.
    ``rotor_spin[i]`` is the sign of rotor i's yaw reaction torque per newton of thrust (z-up).
    """

    name: str = "4s"
    mass: float = 0.752  # kg
    inertia: np.ndarray = field(default_factory=lambda: np.array([0.0025, 0.0021, 0.0043]))  # kg m^2 diag
    rotor_positions: np.ndarray = field(
        default_factory=lambda: np.array(
            [[0.075, -0.10, 0.0], [-0.075, 0.10, 0.0], [0.075, 0.10, 0.0], [-0.075, -0.10, 0.0]]
        )
    )  # (4, 3) m
    rotor_spin: np.ndarray = field(default_factory=lambda: np.array([-1.0, -1.0, 1.0, 1.0]))  # (4,)
    thrust_coeff: float = 1.562522e-6  # N/(rad/s)^2
    thrust_min: float = 0.0  # N per rotor
    thrust_max: float = 8.5  # N per rotor
    yaw_torque_coeff: float = 0.022  # N m / N
    motor_tau: float = 0.033  # s
    rate_limits: np.ndarray = field(default_factory=lambda: np.array([10.0, 10.0, 4.0]))  # rad/s
    gravity: float = 9.81  # m/s^2
    rate_gain: np.ndarray = field(default_factory=lambda: np.array([20.0, 20.0, 10.0]))  # 1/s
    collision_half_size: np.ndarray = field(default_factory=lambda: np.array([0.12, 0.14, 0.03]))  # m
    aero: AeroParams = field(default_factory=AeroParams)
    source: str = "<defaults>"

    # ---- derived quantities (never stored twice) ----
    @property
    def collective_thrust_max(self) -> float:
        """Maximum total thrust, N."""
        return 4.0 * self.thrust_max

    @property
    def accel_max(self) -> float:
        """Maximum mass-normalized collective thrust c, m/s^2."""
        return self.collective_thrust_max / self.mass

    @property
    def hover_thrust_per_rotor(self) -> float:
        return self.mass * self.gravity / 4.0

    @property
    def omega_max(self) -> float:
        """Maximum rotor speed, rad/s."""
        return float(np.sqrt(self.thrust_max / self.thrust_coeff))

    @property
    def allocation(self) -> np.ndarray:
        """(4, 4) matrix A with [T_total, tau_x, tau_y, tau_z] = A @ f for rotor thrusts f (N, N m)."""
        x, y = self.rotor_positions[:, 0], self.rotor_positions[:, 1]
        return np.stack([np.ones(4), y, -x, self.yaw_torque_coeff * self.rotor_spin])

    @property
    def allocation_inv(self) -> np.ndarray:
        return np.linalg.inv(self.allocation)

    def replace(self, **changes: Any) -> DroneParams:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        def conv(v: Any) -> Any:
            if isinstance(v, np.ndarray):
                return v.tolist()
            if dataclasses.is_dataclass(v):
                return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
            return v

        return {f.name: conv(getattr(self, f.name)) for f in dataclasses.fields(self) if f.name != "source"}


_VECTOR_SHAPES = {
    "inertia": (3,),
    "rotor_positions": (4, 3),
    "rotor_spin": (4,),
    "rate_limits": (3,),
    "rate_gain": (3,),
    "collision_half_size": (3,),
    "drag_linear": (3,),
    "drag_quadratic": (3,),
}
# Physical range of each field, (lowest, highest, unit), both ends allowed. Wide enough for any quadrotor this
# simulator is meant for, from a ~20 g tiny whoop to a heavy-lift frame; a value outside is a typo or a unit slip
# (g for kg, ms for s) that would otherwise give a world that flies nonsense or blows up. Why each bound:
_RANGES: dict[str, tuple[float, float, str]] = {
    "mass": (0.01, 100.0, "kg"),  # a tiny whoop is ~0.02 kg; above 100 kg is no longer a multirotor drone
    "inertia": (1e-6, 10.0, "kg m^2"),  # tiny whoop ~1e-5; a 100 kg frame ~10; 1e-12 makes every torque a flip
    "rotor_positions": (-2.0, 2.0, "m"),  # a 4 m wheelbase is the largest multirotor frame
    "rotor_spin": (-1.0, 1.0, "-"),  # a sign: only -1 or +1 (checked in drone_from_dict)
    "thrust_coeff": (1e-10, 1e-2, "N/(rad/s)^2"),  # whoop props ~4e-9, 4s 1.6e-6, heavy-lift props ~4e-4
    "thrust_min": (0.0, 1000.0, "N"),  # per rotor; below thrust_max (checked across fields)
    "thrust_max": (0.01, 1000.0, "N"),  # per rotor: a whoop motor gives ~0.1 N, a heavy-lift motor ~500 N
    "yaw_torque_coeff": (0.0, 0.5, "m"),  # N m per N of thrust: props give 0.01-0.05
    "motor_tau": (1e-3, 1.0, "s"),  # ESCs and motors spin up in 10-100 ms; below 1 ms is a ms/s slip
    "rate_limits": (0.01, 50.0, "rad/s"),  # racing drones command up to ~35 rad/s (2000 deg/s)
    "gravity": (1.0, 30.0, "m/s^2"),  # from the Moon (1.6) to Jupiter (24.8)
    # the body-rate P loop runs at the 2.5 ms physics step: K dt must stay well below the explicit limit of 2
    "rate_gain": (0.1, 200.0, "1/s"),
    "collision_half_size": (0.005, 5.0, "m"),  # the hull box: a few mm (whoop frame height) to a 10 m frame
    "drag_linear": (0.0, 50.0, "N/(m/s)"),  # 4s 0.26-0.42; a large frame a few
    "drag_quadratic": (0.0, 10.0, "N/(m/s)^2"),  # 1/2 rho Cd A: Cd A of 16 m^2 at the top
    "prop_diameter": (0.01, 2.0, "m"),  # 31 mm whoop props to 80 inch heavy-lift props
    "zero_thrust_advance_ratio": (0.05, 3.0, "-"),  # J0 ~ pitch / diameter: 0.3-2 for real props
    "h_force_coeff": (0.0, 1e-2, "N/(m/s)/(rad/s)"),  # 4s 2e-5
    "air_density": (0.01, 5.0, "kg/m^3"),  # from Mars' surface (0.02) to 4 x sea level
    # the simulator's command delay line holds MAX_LATENCY (quadrace.sim.Sim's default max_latency)
    "latency": (0.0, MAX_LATENCY, "s"),
}
# 4 * thrust_max / (mass * gravity): the fastest racing drones reach ~15; 50 leaves room and refuses 1e12 N thrust
MAX_THRUST_TO_WEIGHT = 50.0


def _check_field(src: str, name: str, value: Any, default: Any, prefix: str = "") -> Any:
    """One field checked against its default's type, its shape and its physical range (``_RANGES``)."""
    where = f"{src}: field '{prefix}{name}'"
    if isinstance(default, np.ndarray):
        try:
            arr = np.asarray(value, dtype=float)
        except (TypeError, ValueError, OverflowError):  # OverflowError: an integer too large for a float
            raise ConfigError(f"{where}: expected numbers, got {value!r}") from None
        if arr.shape != _VECTOR_SHAPES[name]:
            raise ConfigError(f"{where}: expected shape {_VECTOR_SHAPES[name]}, got {arr.shape} ({value!r})")
        out: Any = arr
    elif isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        try:
            out = float(value)
        except OverflowError:
            raise ConfigError(f"{where}: must be finite, got {value!r}") from None
        arr = np.asarray(out)
    else:
        return str(value)
    if not np.all(np.isfinite(arr)):
        raise ConfigError(f"{where}: must be finite, got {value!r}")
    lo, hi, unit = _RANGES[name]
    if np.any(arr < lo) or np.any(arr > hi):
        raise ConfigError(f"{where}: must be in [{lo:g}, {hi:g}] {unit}, got {value!r}")
    return out


def drone_from_dict(data: dict[str, Any], source: str = "<dict>") -> DroneParams:
    """Build validated ``DroneParams`` from a mapping (unknown keys are errors, missing keys keep defaults)."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping of drone fields, got {type(data).__name__}")
    base = DroneParams()
    kwargs: dict[str, Any] = {}
    known = {f.name for f in dataclasses.fields(DroneParams)} - {"aero", "source"}
    for key, value in data.items():
        if key == "aero":
            continue
        if key not in known:
            raise ConfigError(f"{source}: unknown field '{key}' (known: {', '.join(sorted(known))})")
        kwargs[key] = _check_field(source, key, value, getattr(base, key))
    aero_data = data.get("aero", {}) or {}
    if not isinstance(aero_data, dict):
        raise ConfigError(f"{source}: field 'aero' must be a mapping, got {aero_data!r}")
    aero_base = AeroParams()
    aero_known = {f.name for f in dataclasses.fields(AeroParams)}
    aero_kwargs: dict[str, Any] = {}
    for key, value in aero_data.items():
        if key not in aero_known:
            raise ConfigError(f"{source}: unknown field 'aero.{key}' (known: {', '.join(sorted(aero_known))})")
        aero_kwargs[key] = _check_field(source, key, value, getattr(aero_base, key), prefix="aero.")
    spin = kwargs.get("rotor_spin")
    if spin is not None and not np.all(np.isin(spin, (-1.0, 1.0))):
        raise ConfigError(f"{source}: field 'rotor_spin' must hold only -1 or +1, got {spin.tolist()}")
    params = DroneParams(**kwargs, aero=AeroParams(**aero_kwargs), source=source)
    if params.thrust_min >= params.thrust_max:
        raise ConfigError(f"{source}: thrust_min {params.thrust_min} must be < thrust_max {params.thrust_max}")
    if params.collective_thrust_max <= params.mass * params.gravity:
        raise ConfigError(f"{source}: 4 * thrust_max = {params.collective_thrust_max} N cannot lift "
                          f"mass {params.mass} kg")
    if params.collective_thrust_max > MAX_THRUST_TO_WEIGHT * params.mass * params.gravity:
        raise ConfigError(f"{source}: 4 * thrust_max = {params.collective_thrust_max} N is more than "
                          f"{MAX_THRUST_TO_WEIGHT:g} x the weight of mass {params.mass} kg (no quadrotor has a "
                          f"thrust-to-weight ratio beyond ~15)")
    if abs(np.linalg.det(params.allocation)) < 1e-12:
        raise ConfigError(f"{source}: rotor_positions/rotor_spin give a singular allocation matrix")
    return params


def load_drone(name_or_path: str | Path = "4s") -> DroneParams:
    """Load a drone by name (``assets/drones/<name>.yaml``) or by path to a YAML file."""
    path = resolve(name_or_path, ASSETS_DIR / "drones", "drone")
    return drone_from_dict(read_yaml(path, "drone"), source=str(path))
