"""Race track files: YAML in ``assets/tracks/`` (or any path), validated into a ``Track``
(``quadrace.track_geometry``: gate frames, corners, pass test), and back.

YAML schema (angles in degrees, lengths in m)::

    name: circle
    task: racing            # racing | hover
    gates:                  # racing only; in flying order
      - pos: [x, y, z]
        yaw_deg: 90         # or quat: [w, x, y, z]; optional size: 1.5 (free opening), bar: 0.2
    start: {pos: [x, y, z], yaw_deg: 0}
    world_box: {min: [x, y, z], max: [x, y, z]}
    laps: 1
    time_limit: 20.0        # s
    target: [0, 0, 5]       # hover only
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from quadrace import ASSETS_DIR, ConfigError
from quadrace.rotations import matrix_to_quat, quat_from_yaw, quat_to_matrix
from quadrace.tasks import TASKS
from quadrace.track_geometry import Track
from quadrace.yaml_files import read_yaml, resolve

TRACKS_DIR = ASSETS_DIR / "tracks"
DEFAULT_GATE_SIZE = 1.5  # m, free opening (square)
DEFAULT_BAR_WIDTH = 0.2  # m
GATE_DEPTH = 0.1  # m, thickness of the frame along the pass direction
MAX_GATES, MAX_LAPS = 1000, 1000
MAX_COORD = 10_000.0  # m: any coordinate beyond this is a typo (and breaks float32 physics)
MIN_CLEARANCE = 0.1  # m between the start / hover target and the world box faces
GROUND_Z = 0.0  # m, the ground plane of the MuJoCo world (quadrace.world): the world box may not reach below it
# s: below 0.1 s (5 control steps at 50 Hz) an episode ends before a policy can act; above an hour is a typo
MIN_TIME_LIMIT, MAX_TIME_LIMIT = 0.1, 3600.0
# m, free opening: below 0.1 m no drone fits through (a tiny whoop spans ~0.1 m); above 100 m is no gate
MIN_GATE_SIZE, MAX_GATE_SIZE = 0.1, 100.0
# m, frame bar width: a 1 cm rod to a 10 m wall; a zero or 1e-300 m bar has no collision geometry to hit
MIN_BAR_WIDTH, MAX_BAR_WIDTH = 0.01, 10.0


def _vec(src: str, fieldname: str, value: Any, n: int) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError, OverflowError):  # OverflowError: an integer too large for a float
        raise ConfigError(f"{src}: field '{fieldname}' must be {n} numbers, got {value!r}") from None
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise ConfigError(f"{src}: field '{fieldname}' must be {n} finite numbers, got {value!r}")
    if np.any(np.abs(arr) > MAX_COORD):
        raise ConfigError(f"{src}: field '{fieldname}' has a value beyond +-{MAX_COORD:g}, got {value!r}")
    return arr


def _num(src: str, fieldname: str, value: Any, lo: float = -MAX_COORD, hi: float = MAX_COORD,
         unit: str = "") -> float:
    """A finite number in [lo, hi] (an integer of any size is a number: one too large for a float is refused
    here, not later as an overflow); the error names the allowed range."""
    try:
        number = float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else math.nan
    except OverflowError:
        number = math.inf
    if not math.isfinite(number) or not lo <= number <= hi:
        raise ConfigError(f"{src}: field '{fieldname}' must be a finite number within [{lo:g}, {hi:g}]"
                          f"{' ' + unit if unit else ''}, got {value!r}")
    return number


def _gate_rotation(src: str, where: str, gate: dict[str, Any]) -> np.ndarray:
    if "quat" in gate and "yaw_deg" in gate:
        raise ConfigError(f"{src}: {where}: give either 'quat' or 'yaw_deg', not both")
    if "quat" in gate:
        q = _vec(src, f"{where}.quat", gate["quat"], 4)
        norm = np.linalg.norm(q)
        if norm < 1e-9:
            raise ConfigError(f"{src}: {where}.quat has zero norm: {gate['quat']!r}")
        return quat_to_matrix(q / norm)
    yaw = np.deg2rad(_num(src, f"{where}.yaw_deg", gate.get("yaw_deg", 0.0), unit="deg"))
    return quat_to_matrix(quat_from_yaw(yaw))


_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


def _name(src: str, value: Any) -> str:
    """Track names become file names (plots, run folders): no path separators, no leading dot, <= 64 chars."""
    name = str(value)
    if not _NAME.match(name) or ".." in name:
        raise ConfigError(f"{src}: field 'name' must be 1-64 letters, digits, '_', '-' or '.' (not starting with "
                          f"'.' and without '..'), got {value!r}")
    return name


def _check_overlaps(src: str, pos: np.ndarray, size: np.ndarray, bar: np.ndarray) -> None:
    """Two frames closer than their outer half sizes would intersect. Vectorized per gate: O(n^2) arithmetic
    in numpy (1,000 gates in ~10 ms), not in Python."""
    half = 0.5 * (size + bar)
    for i in range(len(pos) - 1):
        dist = np.linalg.norm(pos[i + 1:] - pos[i], axis=1)
        hit = np.nonzero(dist < half[i] + half[i + 1:])[0]
        if hit.size:
            j = i + 1 + int(hit[0])
            raise ConfigError(f"{src}: gates[{i}] and gates[{j}] overlap (centres {dist[hit[0]]:.2f} m apart, "
                              f"need >= {half[i] + half[j]:.2f} m)")


def track_from_dict(data: Any, source: str = "<dict>") -> Track:
    """Validate a parsed track mapping and build a ``Track`` (errors name the file, field and value)."""
    src = source
    if not isinstance(data, dict):
        raise ConfigError(f"{src}: expected a mapping at the top level, got {type(data).__name__}")
    known = {"name", "description", "task", "gates", "start", "world_box", "laps", "time_limit", "target"}
    for key in data:
        if key not in known:
            raise ConfigError(f"{src}: unknown field '{key}' (known: {', '.join(sorted(known))})")
    task = data.get("task", "racing")
    if not isinstance(task, str) or task not in TASKS:
        raise ConfigError(f"{src}: field 'task' must be one of {', '.join(repr(t) for t in TASKS)}, got {task!r}")
    gates = data.get("gates", []) or []
    if not isinstance(gates, list):
        raise ConfigError(f"{src}: field 'gates' must be a list, got {gates!r}")
    if task == "racing" and not gates:
        raise ConfigError(f"{src}: a racing track needs at least one gate in 'gates'")
    if len(gates) > MAX_GATES:
        raise ConfigError(f"{src}: {len(gates)} gates; a track may have at most {MAX_GATES}")
    pos, rot, size, bar = [], [], [], []
    for i, gate in enumerate(gates):
        where = f"gates[{i}]"
        if not isinstance(gate, dict):
            raise ConfigError(f"{src}: {where} must be a mapping, got {gate!r}")
        for key in gate:
            if key not in ("pos", "yaw_deg", "quat", "size", "bar"):
                raise ConfigError(f"{src}: {where}: unknown field '{key}'")
        if "pos" not in gate:
            raise ConfigError(f"{src}: {where}: missing field 'pos'")
        pos.append(_vec(src, f"{where}.pos", gate["pos"], 3))
        rot.append(_gate_rotation(src, where, gate))
        size.append(_num(src, f"{where}.size", gate.get("size", DEFAULT_GATE_SIZE), MIN_GATE_SIZE, MAX_GATE_SIZE,
                         "m"))
        bar.append(_num(src, f"{where}.bar", gate.get("bar", DEFAULT_BAR_WIDTH), MIN_BAR_WIDTH, MAX_BAR_WIDTH, "m"))
    gate_pos = np.array(pos).reshape(-1, 3)
    gate_size = np.array(size, dtype=float)
    gate_bar = np.array(bar, dtype=float)
    _check_overlaps(src, gate_pos, gate_size, gate_bar)
    start = data.get("start", {}) or {}
    if not isinstance(start, dict) or "pos" not in start:
        raise ConfigError(f"{src}: field 'start' must be a mapping with 'pos' (and optional 'yaw_deg')")
    start_pos = _vec(src, "start.pos", start["pos"], 3)
    start_yaw = np.deg2rad(_num(src, "start.yaw_deg", start.get("yaw_deg", 0.0), unit="deg"))
    box = data.get("world_box")
    if not isinstance(box, dict) or "min" not in box or "max" not in box:
        raise ConfigError(f"{src}: field 'world_box' must be a mapping with 'min' and 'max'")
    box_min, box_max = _vec(src, "world_box.min", box["min"], 3), _vec(src, "world_box.max", box["max"], 3)
    if np.any(box_min >= box_max):
        raise ConfigError(f"{src}: world_box.min {box_min.tolist()} must be < world_box.max {box_max.tolist()}")
    if box_min[2] < GROUND_Z:
        raise ConfigError(f"{src}: field 'world_box.min' z = {box_min[2]:g} lies below the ground: it must be in "
                          f"[{GROUND_Z:g}, {MAX_COORD:g}] m (z = 0 is the ground plane; a box below it would let a "
                          f"vehicle fly through the floor)")
    for name, p in [("start.pos", start_pos)] + [(f"gates[{i}].pos", p) for i, p in enumerate(pos)]:
        if np.any(p < box_min) or np.any(p > box_max):
            raise ConfigError(f"{src}: {name} {p.tolist()} lies outside world_box")
    laps = data.get("laps", 1)
    if isinstance(laps, bool) or not isinstance(laps, int) or not 1 <= laps <= MAX_LAPS:
        raise ConfigError(f"{src}: field 'laps' must be an integer in [1, {MAX_LAPS}], got {laps!r}")
    target = _vec(src, "target", data.get("target", start_pos.tolist()), 3)
    # Start and hover target away from the box faces: a start on the ground (or a target outside the box)
    # would end every episode at step 0.
    for name, p in (("start.pos", start_pos), ("target", target)):
        if np.any(p < box_min + MIN_CLEARANCE) or np.any(p > box_max - MIN_CLEARANCE):
            raise ConfigError(f"{src}: {name} {p.tolist()} must lie inside world_box with {MIN_CLEARANCE} m to "
                              f"spare (box {box_min.tolist()} .. {box_max.tolist()}; z = box min is the ground)")
    time_limit = _num(src, "time_limit", data.get("time_limit", 20.0), MIN_TIME_LIMIT, MAX_TIME_LIMIT, "s")
    return Track(
        name=_name(src, data.get("name", Path(src).stem)),
        task=task,
        gate_pos=gate_pos,
        gate_rot=np.array(rot).reshape(-1, 3, 3),
        gate_size=gate_size,
        gate_bar=gate_bar,
        start_pos=start_pos,
        start_yaw=float(start_yaw),
        box_min=box_min,
        box_max=box_max,
        laps=laps,
        time_limit=time_limit,
        target=target,
        source=src,
    )


def builtin_tracks() -> list[str]:
    return sorted(p.stem for p in TRACKS_DIR.glob("*.yaml"))


def load_track(name_or_path: str | Path) -> Track:
    """Load a built-in track by name (``hover``, ``circle``, ``splits``, ...) or a YAML file by path."""
    path = resolve(name_or_path, TRACKS_DIR, "track")
    return track_from_dict(read_yaml(path, "track"), source=str(path))


def track_to_dict(t: Track) -> dict[str, Any]:
    """A ``Track`` back to the YAML mapping ``track_from_dict`` reads (gate orientation as a quaternion)."""
    d: dict[str, Any] = {
        "name": t.name, "task": t.task, "laps": int(t.laps), "time_limit": float(t.time_limit),
        "start": {"pos": t.start_pos.tolist(), "yaw_deg": float(np.degrees(t.start_yaw))},
        "world_box": {"min": t.box_min.tolist(), "max": t.box_max.tolist()},
    }
    if t.num_gates:
        d["gates"] = [{"pos": t.gate_pos[i].tolist(), "quat": matrix_to_quat(t.gate_rot[i]).tolist(),
                       "size": float(t.gate_size[i]), "bar": float(t.gate_bar[i])} for i in range(t.num_gates)]
    else:
        d["target"] = t.target.tolist()
    return d
