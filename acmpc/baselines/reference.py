"""A time-indexed reference trajectory (the time-optimal planner's output, the tracking MPC's input).

``Reference`` holds K samples of the full rotor-level state and inputs (SI units, world z-up, body FLU,
quaternions w-x-y-z body -> world, docs/conventions.md)::

    t (K,) s from the start   p (K, 3) m   q (K, 4)   v (K, 3) m/s   omega (K, 3) rad/s body
    thrust (K, 4) N per rotor (the world's rotor order)   c (K,) m/s^2 = sum(thrust) / m (the world's action)

plus ``meta`` (track name and hash, drone hash, planner settings, solver status). Files are ``.npz`` of plain
arrays and one JSON string (loaded with ``allow_pickle=False``: a reference file never runs code).
Sampling (``sample``) is linear in time for p, v, omega, c and a normalized lerp for q; before 0 and past the
end the first / last sample is held.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from quadrace import ConfigError
from quadrace.drone import DroneParams
from quadrace.track import Track

FORMAT = "quadrace-reference"
VERSION = 1
ARRAYS = ("t", "p", "q", "v", "omega", "thrust", "c")


def _digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=_plain).encode()).hexdigest()[:16]


def _plain(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return np.round(v.astype(float), 9).tolist()
    if isinstance(v, (np.floating, np.integer)):
        return float(v)
    return str(v)


def track_hash(track: Track) -> str:
    """What makes two tracks the same race: gates (pose, size), start, laps (not the name or the file)."""
    return _digest({"gate_pos": track.gate_pos, "gate_rot": track.gate_rot, "gate_size": track.gate_size,
                    "start_pos": track.start_pos, "start_yaw": round(float(track.start_yaw), 9),
                    "laps": track.laps, "task": track.task, "target": track.target})


def drone_hash(drone: DroneParams) -> str:
    return _digest(drone.to_dict())


def make_continuous(q: np.ndarray) -> np.ndarray:
    """(K, 4) quaternions with signs flipped so that consecutive ones have a non-negative dot product."""
    q = np.array(q, dtype=float)
    for k in range(1, q.shape[0]):  # K is a few hundred samples, once per plan
        if np.dot(q[k], q[k - 1]) < 0:
            q[k] = -q[k]
    return q


@dataclass
class Reference:
    t: np.ndarray
    p: np.ndarray
    q: np.ndarray
    v: np.ndarray
    omega: np.ndarray
    thrust: np.ndarray
    c: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        K = self.t.shape[0]
        shapes = {"t": (K,), "p": (K, 3), "q": (K, 4), "v": (K, 3), "omega": (K, 3), "thrust": (K, 4), "c": (K,)}
        for name, shape in shapes.items():
            arr = np.asarray(getattr(self, name), dtype=float)
            if arr.shape != shape:
                raise ConfigError(f"reference: array '{name}' must have shape {shape}, got {arr.shape}")
            if not np.all(np.isfinite(arr)):
                raise ConfigError(f"reference: array '{name}' has non-finite values")
            setattr(self, name, arr)
        if K < 2 or np.any(np.diff(self.t) <= 0):
            raise ConfigError("reference: 't' must hold >= 2 strictly increasing times")
        self.q = make_continuous(self.q / np.linalg.norm(self.q, axis=1, keepdims=True))

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])

    # ------------------------------------------------------------------ sampling
    def sample(self, t: np.ndarray, coast: bool = False) -> dict[str, np.ndarray]:
        """Reference at times ``t`` (any shape S) -> dict of p (S,3), q (S,4), v (S,3), omega (S,3), c (S,),
        thrust (S,4). Clamped to [t_0, t_end] (the first / last sample is held outside); with ``coast`` the
        reference flies on after t_end under its last thrust and attitude held (p, v of the constant
        acceleration ``end_acceleration``: through the finish gate instead of stopping in it, and consistent
        with the held inputs; attitude, rates, thrust held)."""
        t_raw = np.asarray(t, dtype=float)
        t = np.clip(t_raw, self.t[0], self.t[-1])
        i = np.clip(np.searchsorted(self.t, t, side="right") - 1, 0, self.t.shape[0] - 2)
        w = ((t - self.t[i]) / (self.t[i + 1] - self.t[i]))[..., None]
        out = {}
        for name in ("p", "v", "omega", "thrust"):
            a = getattr(self, name)
            out[name] = (1.0 - w) * a[i] + w * a[i + 1]
        out["c"] = (1.0 - w[..., 0]) * self.c[i] + w[..., 0] * self.c[i + 1]
        q = (1.0 - w) * self.q[i] + w * self.q[i + 1]  # neighbours have dot >= 0 (make_continuous): nlerp is safe
        out["q"] = q / np.linalg.norm(q, axis=-1, keepdims=True)
        if coast:
            dt = np.maximum(t_raw - self.t[-1], 0.0)[..., None]
            acc = self.end_acceleration()
            out["p"] = out["p"] + dt * self.v[-1] + 0.5 * dt ** 2 * acc
            out["v"] = out["v"] + dt * acc
        return out

    def end_acceleration(self) -> np.ndarray:
        """(3,) m/s^2: the acceleration of the last sample's thrust and attitude held, c R(q) e_z - g e_z (g from
        the planner's meta; references planned before it recorded g: 9.81, the shipped drone's)."""
        from quadrace.rotations import quat_to_matrix

        g = float(self.meta.get("gravity", 9.81))
        return self.c[-1] * quat_to_matrix(self.q[-1])[:, 2] - np.array([0.0, 0.0, g])

    # ------------------------------------------------------------------ identity checks
    def check_matches(self, track: Track, drone: DroneParams, source: str = "reference") -> None:
        """Refuse a reference planned for another track or drone (a clear error naming both)."""
        want_t, want_d = track_hash(track), drone_hash(drone)
        got_t, got_d = self.meta.get("track_hash"), self.meta.get("drone_hash")
        if got_t != want_t:
            raise ConfigError(f"{source}: planned for track '{self.meta.get('track')}' (hash {got_t}), not for "
                              f"track '{track.name}' (hash {want_t}); plan it again: quadrace plan {track.name}")
        if got_d != want_d:
            raise ConfigError(f"{source}: planned for drone '{self.meta.get('drone')}' (hash {got_d}), not for "
                              f"drone '{drone.name}' (hash {want_d}); plan it again")

    # ------------------------------------------------------------------ files
    def save(self, path: str | Path) -> Path:
        import io

        from acmpc.checkpoint import atomic_write_bytes

        buf = io.BytesIO()
        meta = {"format": FORMAT, "version": VERSION, **self.meta}
        np.savez(buf, **{k: getattr(self, k) for k in ARRAYS}, meta=np.array(json.dumps(meta, default=_plain)))
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(path, buf.getvalue())
        return path

    @classmethod
    def load(cls, path: str | Path) -> Reference:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"{path}: no such reference file (make one with 'quadrace plan TRACK --out {path}')")
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except Exception as exc:  # zip / npy errors of a damaged or foreign file
            raise ConfigError(f"{path}: not a reference file ({type(exc).__name__}: {exc})") from None
        if "meta" not in data:
            raise ConfigError(f"{path}: not a reference file (no 'meta' entry)")
        try:
            meta = json.loads(str(data.pop("meta")))
        except json.JSONDecodeError as exc:
            raise ConfigError(f"{path}: 'meta' is not valid JSON ({exc})") from None
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise ConfigError(f"{path}: not a quadrace reference (format {meta.get('format')!r})")
        if meta.get("version") != VERSION:
            raise ConfigError(f"{path}: reference version {meta.get('version')!r}, this quadrace reads {VERSION}")
        missing = [k for k in ARRAYS if k not in data]
        if missing:
            raise ConfigError(f"{path}: reference lacks arrays {missing}")
        try:
            return cls(**{k: data[k] for k in ARRAYS}, meta=meta)
        except ConfigError as exc:
            raise ConfigError(f"{path}: {exc}") from None

    @classmethod
    def hover(cls, track: Track, drone: DroneParams, duration: float | None = None) -> Reference:
        """A constant reference: level, at rest at the hover task's target (the hover track needs no planner)."""
        from quadrace.rotations import quat_from_yaw

        T = float(duration or track.time_limit)
        t = np.array([0.0, T])
        q = np.tile(quat_from_yaw(track.start_yaw), (2, 1))
        f = np.full((2, 4), drone.mass * drone.gravity / 4)
        return cls(t=t, p=np.tile(track.target, (2, 1)), q=q, v=np.zeros((2, 3)), omega=np.zeros((2, 3)),
                   thrust=f, c=f.sum(1) / drone.mass,
                   meta={"track": track.name, "track_hash": track_hash(track), "drone": drone.name,
                         "drone_hash": drone_hash(drone), "planner": "hover", "lap_time": None})
