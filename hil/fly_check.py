"""``quadrace fly-check``: fly policies on a real PX4 SITL build with the default ``fly`` command and tabulate.

Each flight is one ``quadrace fly --hil px4-sitl --px4-build BUILD --policy P --track T --state S --yes`` in its own
process (a fresh PX4 each time, one at a time: lockstep flights are time-sensitive), optionally with a forced
ending (``--force-ending KIND@SECONDS``) to check that every way a race can end is safe. The table compares each
flight with the policy's card and with the track box, from the flight's own ``result.json`` and ``flight.npz``:

- a lap flight passes when all gates are passed, nothing crashed, no safety trigger fired and PX4 disarmed on the
  ground;
- a forced ending passes when nothing crashed, PX4 disarmed on the ground (quadrace never disarms in the air), and
  the true path never left the track box by more than the brake's stopping distance from the policy's top speed
  plus 1 m (the room ``fly`` gives the brake).

Writes ``table.md`` and ``flights.json`` into ``--out`` after every flight (a killed check keeps what it flew).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hil.fly_args import FORCED_ENDINGS

STATES = ("mocap", "px4")
FLIGHT_TIMEOUT_S = 300.0  # one SITL flight: PX4 boot + take-off + lap + landing is ~45-90 s


@dataclass(frozen=True)
class CheckFlight:
    """One flight of the check: a policy on its track, a state source, optionally a forced ending."""

    policy: str
    track: str
    state: str  # mocap | px4
    ending: str | None = None  # KIND@SECONDS (hil.fly_args.parse_force_ending), None: fly the lap
    repeat: int = 0

    @property
    def name(self) -> str:
        end = f"_{self.ending.replace('@', 'at')}" if self.ending else ""
        return f"{self.policy}_{self.state}{end}_r{self.repeat}"


def plan_flights(policies: list[str], states: tuple[str, ...] = STATES, repeats: int = 1,
                 endings: tuple[str, ...] = (), ending_at: float = 2.0, ending_state: str = "mocap",
                 ending_policies: list[str] | None = None) -> list[CheckFlight]:
    """Every policy x state x repeat as a lap, then every forced ending (at race time ``ending_at`` s) for each
    of ``ending_policies`` (default: the first policy of each track) on ``ending_state``."""
    from hil.shipped import policy_track

    flights = [CheckFlight(p, policy_track(p), s, None, r) for p in policies for s in states for r in range(repeats)]
    if endings:
        if ending_policies is None:
            by_track: dict[str, str] = {}
            for p in policies:
                by_track.setdefault(policy_track(p), p)
            ending_policies = list(by_track.values())
        for kind in endings:
            if kind not in FORCED_ENDINGS:
                raise ValueError(f"unknown forced ending {kind!r} (choose {', '.join(FORCED_ENDINGS)})")
        flights += [CheckFlight(p, policy_track(p), ending_state, f"{k}@{ending_at:g}")
                    for p in ending_policies for k in endings]
    return flights


def fly_command(f: CheckFlight, px4_build: str, out: Path, sitl_ekf2: str = "gps") -> list[str]:
    """The ``quadrace fly`` command line of one flight (the README's, plus --out, a forced ending and an EKF2
    aiding other than the default)."""
    cmd = [sys.executable, "-m", "quadrace", "fly", "--hil", "px4-sitl", "--px4-build",
           str(px4_build), "--policy", f.policy, "--track", f.track, "--state", f.state, "--yes", "--out", str(out)]
    cmd += ["--sitl-ekf2", sitl_ekf2] if sitl_ekf2 != "gps" else []
    return cmd + (["--force-ending", f.ending] if f.ending else [])


def _card(policy: str) -> dict[str, Any]:
    from hil.shipped import resolve

    path = Path(resolve(policy)).with_suffix(".json")
    return json.loads(path.read_text()) if path.exists() else {}


def card_lap(card: dict[str, Any]) -> float | None:
    """The card's realistic-world mean lap (s), the number a SITL lap is compared with."""
    for cell in card.get("eval", {}).get("cells", []):
        if cell.get("cell") == "realistic":
            return cell.get("lap_time_mean")
    return None


def box_excursion(truth_p: np.ndarray, box_min, box_max) -> float:
    """Largest distance (m) the true path (T, >= 3) went outside the axis-aligned track box; 0 inside."""
    p = np.asarray(truth_p, dtype=float)[:, :3]
    if len(p) == 0:
        return 0.0
    over = np.maximum(np.asarray(box_min) - p, 0.0) + np.maximum(p - np.asarray(box_max), 0.0)
    return float(np.linalg.norm(over, axis=1).max())


def summarize(f: CheckFlight, out: Path, rc: int, wall_s: float) -> dict[str, Any]:
    """One table row from a flight's folder (``result.json``, ``flight.npz``)."""
    from hil.controllers import BrakeController
    from quadrace.drone import load_drone
    from quadrace.track import load_track

    row: dict[str, Any] = asdict(f) | {"rc": rc, "wall_s": round(wall_s, 1), "dir": str(out)}
    try:
        r = json.loads((out / "result.json").read_text())
    except (OSError, ValueError) as exc:
        row |= {"pass": False, "why": f"no result.json ({exc.__class__.__name__}); see {out}/fly.log"}
        return row
    track = load_track(f.track)
    card = _card(f.policy)
    env = card.get("envelope", {})
    room = float(BrakeController(load_drone("4s")).stopping_distance(env.get("max_speed", 20.0))) + 1.0
    excursion = None
    try:
        with np.load(out / "flight.npz") as z:
            if "truth_p" in z:
                excursion = round(box_excursion(z["truth_p"], track.box_min, track.box_max), 2)
    except (OSError, ValueError):
        pass
    laps = r.get("lap_times") or []
    clear = r.get("gate_clearance") or {}
    row |= {"gates": f"{r.get('gates_passed', 0)}/{r.get('gates_total', 0)}",
            "lap_s": round(laps[0], 3) if laps else None, "card_lap_s": card_lap(card),
            "clear_min": clear.get("min"), "clear_mean": clear.get("mean"), "max_tilt_deg": r.get("max_tilt_deg"),
            "trigger": r.get("trigger"), "crashed": r.get("crashed"), "landed": r.get("landed"),
            "stopped_at": r.get("stopped_at"), "excursion_m": excursion, "room_m": round(room, 1),
            "px4_failsafes": r.get("px4_failsafes") or [], "params_restored": r.get("params_restored") or [],
            "px4_lap_s": _rounded((r.get("ulog_compare") or {}).get("px4_lap_s")),
            "ulog_diff_m": _rounded((r.get("ulog_compare") or {}).get("position_diff_mean_m"))}
    safe = not r.get("crashed") and bool(r.get("landed")) and (excursion is None or excursion <= room)
    if f.ending is None:
        ok = safe and r.get("trigger") is None and r.get("gates_passed", 0) >= r.get("gates_total", 1) > 0
    else:
        ok = safe and r.get("trigger") is not None  # the forced ending did fire, and was survived
    why = [w for w, bad in (("crash", r.get("crashed")), ("not landed", not r.get("landed")),
                            (f"left the box by {excursion} m", excursion is not None and excursion > room),
                            ("trigger " + str(r.get("trigger")), f.ending is None and r.get("trigger"))) if bad]
    row |= {"pass": bool(ok), "why": "; ".join(why)}
    return row


def _rounded(v: float | None, digits: int = 3) -> float | None:
    return None if v is None else round(float(v), digits)


def run_flight(f: CheckFlight, px4_build: str, out: Path, timeout: float = FLIGHT_TIMEOUT_S,
               sitl_ekf2: str = "gps") -> dict[str, Any]:
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    with open(out / "fly.log", "w") as log:
        try:
            rc = subprocess.run(fly_command(f, px4_build, out, sitl_ekf2), stdout=log, stderr=subprocess.STDOUT,
                                timeout=timeout).returncode
        except subprocess.TimeoutExpired:
            rc = 124
    return summarize(f, out, rc, time.monotonic() - t0)


def _cell(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, list):
        return "; ".join(str(x) for x in v) or "-"
    return str(v)


TABLE_COLS = ("policy", "state", "ending", "gates", "lap_s", "px4_lap_s", "card_lap_s", "clear_min", "clear_mean",
              "max_tilt_deg", "trigger", "crashed", "landed", "excursion_m", "px4_failsafes", "pass")


def table_md(rows: list[dict[str, Any]]) -> str:
    head = "| " + " | ".join(TABLE_COLS) + " |\n|" + "---|" * len(TABLE_COLS) + "\n"
    body = "".join("| " + " | ".join(_cell(r.get(c)) for c in TABLE_COLS) + " |\n" for r in rows)
    laps = [r for r in rows if r.get("ending") is None]
    ends = [r for r in rows if r.get("ending") is not None]
    tail = f"\nlaps: {sum(r['pass'] for r in laps)}/{len(laps)} pass"
    for s in STATES:
        sel = [r for r in laps if r["state"] == s]
        if sel:
            tail += f" ({s} {sum(r['pass'] for r in sel)}/{len(sel)})"
    if ends:
        tail += f"; forced endings: {sum(r['pass'] for r in ends)}/{len(ends)} safe"
    return head + body + tail + "\n"


def fly_check(flights: list[CheckFlight], px4_build: str, out: str | Path,
              echo: Callable[[str], None] = print, sitl_ekf2: str = "gps") -> list[dict[str, Any]]:
    """Fly ``flights`` one at a time; rewrite ``table.md`` / ``flights.json`` after each. A flight whose folder
    already has a ``result.json`` from an earlier (killed) check is not flown again. ``sitl_ekf2``: ``fly
    --sitl-ekf2``."""
    from acmpc.checkpoint import atomic_write_text

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for i, f in enumerate(flights):
        d = out / f.name
        if (d / "result.json").exists():
            row = summarize(f, d, 0, 0.0)
        else:
            echo(f"[{i + 1}/{len(flights)}] {f.name}: flying")
            row = run_flight(f, px4_build, d, sitl_ekf2=sitl_ekf2)
        rows.append(row)
        echo(f"[{i + 1}/{len(flights)}] {f.name}: gates {row.get('gates')} lap {row.get('lap_s')} s, clearance min "
             f"{row.get('clear_min')} m, trigger {row.get('trigger')}, {'PASS' if row['pass'] else 'FAIL'} "
             f"{row.get('why', '')}")
        atomic_write_text(out / "flights.json", json.dumps(rows, indent=1, default=str) + "\n")
        atomic_write_text(out / "table.md", table_md(rows))
    return rows
