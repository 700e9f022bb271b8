"""Domain-randomization profiles: per-drone plant ranges drawn at every reset (``assets/randomization/*.yaml``).

A profile names the aero ``model`` it applies to and ranges ``[low, high]`` (uniform) for the plant parameters of
``quadrace.sim.Randomization`` (their bounds there; ``EnvConfig.<name>_range`` draws them): ``mass_scale``,
``thrust_coeff_scale`` (the plant's thrust map; the inner loop keeps the nominal one), ``motor_tau`` (s),
``latency`` (s), ``drag_scale`` (linear and quadratic drag) and ``inflow_scale`` (the rotor inflow model's departure
from the static thrust map, 0 = static map) -- the last three on the realistic model only; ``drag_scale`` and
``inflow_scale`` both reaching 0 put the nominal world inside the profile; ``inertia_scale`` (all axes),
``rate_gain_scale`` (the body-rate loop's P gain: another autopilot's tuning), and observation noise ``pos_noise``
(m), ``vel_noise`` (m/s), ``att_noise`` (rad), ``rate_noise`` (rad/s): per drone a standard deviation drawn from
the range, then white noise on what the policy sees every step, and ``pos_drift`` (m): an estimator's correlated
position error (quadrace.env.EnvConfig). Fields left out stay nominal. Checked: known fields, numbers, low <= high,
positive scales, and that the weakest, heaviest plant still lifts itself with margin (thrust-to-weight >= 1.5).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from quadrace import ASSETS_DIR, ConfigError
from quadrace.drone import DroneParams
from quadrace.sim import Randomization
from quadrace.yaml_files import read_yaml, resolve

PROFILES_DIR = ASSETS_DIR / "randomization"
OBSERVATION_FIELDS = {"pos_noise": (0.0, 1.0), "vel_noise": (0.0, 2.0), "att_noise": (0.0, 0.3),
                      "rate_noise": (0.0, 2.0), "pos_drift": (0.0, 1.0)}  # what the policy sees, not the plant
FIELDS = {f.name: f.metadata["bounds"] for f in fields(Randomization)} | OBSERVATION_FIELDS  # the widest ranges
REALISTIC_ONLY = tuple(f.name for f in fields(Randomization) if f.metadata["realistic_only"])
MIN_THRUST_TO_WEIGHT = 1.5


@dataclass(frozen=True)
class Profile:
    name: str
    model: str
    ranges: dict[str, tuple[float, float]]

    def env_overrides(self) -> dict[str, tuple[float, float]]:
        """Keyword arguments of ``EnvConfig`` (``<field>_range``)."""
        return {f"{k}_range": v for k, v in self.ranges.items()}


def profile_from_dict(data: Any, drone: DroneParams, source: str) -> Profile:
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping of randomized fields")
    known = {"name", "description", "model", *FIELDS}
    for key in data:
        if key not in known:
            raise ConfigError(f"{source}: unknown field '{key}' (known: {', '.join(sorted(known))})")
    model = data.get("model", "realistic")
    if model not in ("nominal", "realistic"):
        raise ConfigError(f"{source}: field 'model' must be nominal or realistic, got {model!r}")
    ranges = {}
    for key, (lo_ok, hi_ok) in FIELDS.items():
        if key not in data:
            continue
        v = data[key]
        if not (isinstance(v, list) and len(v) == 2 and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                           for x in v)):
            raise ConfigError(f"{source}: field '{key}' must be [low, high], got {v!r}")
        lo, hi = float(v[0]), float(v[1])
        if not lo <= hi:
            raise ConfigError(f"{source}: field '{key}' has low {lo} > high {hi}")
        if lo < lo_ok or hi > hi_ok:
            raise ConfigError(f"{source}: field '{key}' range [{lo}, {hi}] is outside [{lo_ok}, {hi_ok}]")
        ranges[key] = (lo, hi)
    for key in REALISTIC_ONLY:
        if key in ranges and model != "realistic":
            raise ConfigError(f"{source}: {key} is only simulated on the realistic model (set model: realistic)")
    weakest = ranges.get("thrust_coeff_scale", (1.0, 1.0))[0] * drone.collective_thrust_max
    heaviest = ranges.get("mass_scale", (1.0, 1.0))[1] * drone.mass * drone.gravity
    if weakest / heaviest < MIN_THRUST_TO_WEIGHT:
        raise ConfigError(f"{source}: the weakest, heaviest plant has thrust-to-weight {weakest / heaviest:.2f} "
                          f"(< {MIN_THRUST_TO_WEIGHT}): it cannot fly a race; narrow thrust_coeff_scale / mass_scale")
    return Profile(str(data.get("name", Path(source).stem)), model, ranges)


def load_profile(name_or_path: str | Path, drone: DroneParams) -> Profile:
    path = resolve(name_or_path, PROFILES_DIR, "randomization profile")
    return profile_from_dict(read_yaml(path, "randomization profile"), drone, str(path))
