"""A policy's flight envelope, measured in our world, and the safety limits ``fly`` derives from it.

The envelope is what the policy itself does on the track it was trained for (realistic world, several starts):
its largest tilt, commanded body rate and speed, how close its crossings come to a gate's edge, and the distance
our brake needs from its top speed. ``quadrace export --card`` stores it in the policy card (``NAME.json``,
``envelope``); ``fly`` reads it from there (or measures it for a policy file without a card) and sets its limits
a margin above it, so a racing policy is not stopped for flying the way it was trained to.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from quadrace import ConfigError

TILT_MARGIN_DEG = 25.0  # above the largest tilt seen in the world: the real loop is noisier than the eval
TILT_OFF_ABOVE_DEG = 150.0  # a policy that banks beyond this inverts on purpose (split-S): no tilt limit fits it
SPEED_MARGIN = 1.25  # x the largest speed seen, + SPEED_SLACK m/s
SPEED_SLACK = 2.0
MIN_TRANSFER_CLEARANCE = 0.3  # m: a crossing closer than this to a gate's edge is too tight to transfer


@dataclass(frozen=True)
class FlightEnvelope:
    """What a policy flew in our world. Angles in degrees, rates rad/s (commanded, body FLU), SI otherwise."""

    max_tilt_deg: float
    max_rate: tuple[float, float, float]  # |commanded body rate| per axis, rad/s
    max_speed: float  # m/s
    min_clearance: float  # m, the closest crossing point to a gate's edge over all crossings
    mean_clearance: float  # m
    stopping_distance: float  # m, our brake from max_speed (hil.controllers.BrakeController)
    episodes: int
    success_rate: float
    model: str  # the world it was measured in (realistic)
    seed: int

    def to_dict(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}

    @staticmethod
    def from_dict(d: dict[str, Any], source: str = "card") -> FlightEnvelope:
        try:
            env = FlightEnvelope(max_tilt_deg=float(d["max_tilt_deg"]), max_rate=tuple(float(x) for x in d["max_rate"]),
                                 max_speed=float(d["max_speed"]), min_clearance=float(d["min_clearance"]),
                                 mean_clearance=float(d["mean_clearance"]),
                                 stopping_distance=float(d["stopping_distance"]), episodes=int(d["episodes"]),
                                 success_rate=float(d["success_rate"]), model=str(d["model"]), seed=int(d["seed"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise ConfigError(f"{source}: field 'envelope' is incomplete or malformed ({exc!r})") from None
        for name in ("max_tilt_deg", "max_speed", "stopping_distance"):
            value = getattr(env, name)
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"{source}: field 'envelope.{name}' must be a finite number >= 0, got {value}")
        if not (0.0 <= env.max_tilt_deg <= 180.0) or len(env.max_rate) != 3:
            raise ConfigError(f"{source}: field 'envelope' has max_tilt_deg {env.max_tilt_deg} / max_rate "
                              f"{env.max_rate}: expected [0, 180] deg and 3 rates")
        return env


@dataclass(frozen=True)
class SafetyLimits:
    """The limits ``fly`` enforces in the race phase (hil.safety.Envelope fields), and where they came from."""

    max_tilt_deg: float
    max_speed: float | None  # m/s; None: no speed limit
    source: str

    def describe(self) -> str:
        speed = "none" if self.max_speed is None else f"{self.max_speed:.1f} m/s"
        return f"max tilt {self.max_tilt_deg:.0f} deg, max speed {speed} ({self.source})"


def limits_from_envelope(env: FlightEnvelope, source: str) -> SafetyLimits:
    """Tilt limit = largest tilt + 25 deg (none, i.e. 180, for a policy that flies past 150 deg); speed limit =
    1.25 x its top speed + 2 m/s."""
    tilt = env.max_tilt_deg + TILT_MARGIN_DEG
    tilt = 180.0 if env.max_tilt_deg > TILT_OFF_ABOVE_DEG or tilt > 180.0 else float(math.ceil(tilt))
    return SafetyLimits(max_tilt_deg=tilt, max_speed=round(env.max_speed * SPEED_MARGIN + SPEED_SLACK, 1),
                        source=f"{source}: tilt {env.max_tilt_deg:.0f} deg, speed {env.max_speed:.1f} m/s in "
                               f"{env.episodes} {env.model} episodes")


def crossing_clearances(track, p: np.ndarray, gate: np.ndarray) -> np.ndarray:
    """Clearance (m) of every gate crossing in one trajectory: p (T, 3), gate (T,) the target index per step
    (it grows by one on the step that passed a gate)."""
    p, gate = np.asarray(p, dtype=float), np.asarray(gate)
    if len(p) < 2 or track.num_gates == 0:
        return np.zeros(0)
    k = np.nonzero(np.diff(gate) > 0)[0] + 1  # step k passed gate gate[k - 1]
    if len(k) == 0:
        return np.zeros(0)
    return track.crossing_clearance(gate[k - 1], p[k - 1], p[k])


def envelope_of(replays: list, track, drone, model: str, seed: int) -> FlightEnvelope:
    """The envelope of recorded episodes (``quadrace.render.Replay``: p, q, v, action [c, wx, wy, wz], gate)."""
    from hil.controllers import BrakeController
    from hil.frames import tilt_angle

    tilts, speeds, rates, clear, ok = [], [], [], [], 0
    for r in replays:
        tilts.append(float(np.degrees(tilt_angle(r.q)).max()))
        speeds.append(float(np.linalg.norm(r.v, axis=1).max()))
        if r.action is not None and len(r.action):
            rates.append(np.abs(np.asarray(r.action)[:, 1:4]).max(axis=0))
        if r.gate is not None:
            clear.extend(crossing_clearances(track, r.p, r.gate).tolist())
        ok += int(r.crash is None and r.lap_time is not None)
    clear_a = np.array([c for c in clear if np.isfinite(c)])
    vmax = max(speeds) if speeds else 0.0
    rmax = np.max(rates, axis=0) if rates else np.zeros(3)
    return FlightEnvelope(max_tilt_deg=round(max(tilts), 1) if tilts else 0.0,
                          max_rate=tuple(round(float(x), 2) for x in rmax), max_speed=round(vmax, 2),
                          min_clearance=round(float(clear_a.min()), 3) if len(clear_a) else float("nan"),
                          mean_clearance=round(float(clear_a.mean()), 3) if len(clear_a) else float("nan"),
                          stopping_distance=round(float(BrakeController(drone).stopping_distance(vmax)), 1),
                          episodes=len(replays), success_rate=ok / max(len(replays), 1), model=model, seed=seed)


def measure_envelope(spec: str, model: str = "realistic", episodes: int = 16, seed: int = 12345) -> FlightEnvelope:
    """Fly ``spec`` (a shipped name or a ``.qpol``) ``episodes`` times in our world as the controller the flight
    runtime flies (``ExportedController``, hil.policy_rollout) on the track it was trained for, and return its
    envelope."""
    from hil.export import load_policy
    from hil.policy_rollout import fly_policy_in_world
    from hil.shipped import resolve
    from quadrace.drone import load_drone
    from quadrace.track import track_from_dict

    path = resolve(spec)
    pol = load_policy(path)
    track = track_from_dict(pol.manifest["track"], source=f"{path}:track")
    drone = load_drone(pol.manifest["drone"]["name"])
    replays, _ = fly_policy_in_world(path, model=model, episodes=episodes, seed=seed)
    return envelope_of(replays, track, drone, model, seed)


def envelope_for_policy(spec: str, echo=print) -> tuple[FlightEnvelope, str]:
    """(envelope, where it came from) of a policy to fly: its card's ``envelope`` (a shipped policy, or a
    ``.json`` card beside a ``.qpol``), else measured now in our world (16 realistic episodes)."""
    import json
    from pathlib import Path

    from hil.shipped import resolve

    path = Path(resolve(spec))
    card_path = path.with_suffix(".json")
    if card_path.exists():
        try:
            card = json.loads(card_path.read_text())
        except (OSError, ValueError) as exc:
            raise ConfigError(f"{card_path}: not a readable policy card ({exc})") from None
        if isinstance(card, dict) and "envelope" in card:
            return FlightEnvelope.from_dict(card["envelope"], source=str(card_path)), f"card {card_path.name}"
    echo(f"{path.name}: no card with a flight envelope; measuring it in our world (16 realistic episodes)")
    return measure_envelope(str(path)), "measured now"
