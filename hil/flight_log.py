"""A flight's record: per-tick arrays (npz + CSV + PNG) and ``result.json``."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from hil.flight_config import PHASE_RACE
from hil.state import VehicleState
from quadrace.atomic import save_figure
from quadrace.track import Track

if TYPE_CHECKING:
    from quadrace.render import Replay


class FlightLog:
    """Per-tick arrays; saved as npz + CSV + PNG plots. With ``stream`` every row is also appended to that CSV
    as it is logged (flushed every ``FLUSH_ROWS``), so a killed flight leaves a readable partial log; ``save``
    removes it once the full record is written."""

    COLS = ("t", "phase", "px", "py", "pz", "vx", "vy", "vz", "qw", "qx", "qy", "qz", "wx", "wy", "wz",
            "c", "cmd_wx", "cmd_wy", "cmd_wz", "thrust", "gate")
    FLUSH_ROWS = 25  # 0.5 s at 50 Hz

    def __init__(self, stream: Path | None = None) -> None:
        self.rows: list[list[float]] = []
        self.stream = stream
        self._fh = None

    def add(self, t: float, phase: int, s: VehicleState, action: np.ndarray, thrust: float, gate: int) -> None:
        row = [t, phase, *s.p, *s.v, *s.q, *s.omega, *action, thrust, gate]
        self.rows.append(row)
        if self.stream is not None:
            if self._fh is None:
                self._fh = open(self.stream, "w")  # noqa: SIM115 - open for the whole flight
                self._fh.write(",".join(self.COLS) + "\n")
            self._fh.write(",".join(repr(float(x)) for x in row) + "\n")
            if len(self.rows) % self.FLUSH_ROWS == 0:
                self._fh.flush()

    def close_stream(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    def save(self, out: Path, track: Track, truth: list[np.ndarray] | None = None) -> dict[str, str]:
        out.mkdir(parents=True, exist_ok=True)
        self.close_stream()
        a = np.array(self.rows) if self.rows else np.zeros((0, len(self.COLS)))
        files = {"npz": str(out / "flight.npz"), "csv": str(out / "flight.csv")}
        extra = {"truth_p": np.array(truth)} if truth else {}
        np.savez(files["npz"], **{c: a[:, i] for i, c in enumerate(self.COLS)}, **extra)
        np.savetxt(files["csv"], a, delimiter=",", header=",".join(self.COLS), comments="")
        if len(a):
            files["png"] = str(self._plot(a, out / "flight.png", track, np.array(truth) if truth else None))
        if self.stream is not None and self.stream.exists():
            self.stream.unlink()  # the full record is written
        return files

    def _plot(self, a: np.ndarray, path: Path, track: Track, truth: np.ndarray | None) -> Path:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        col = {c: a[:, i] for i, c in enumerate(self.COLS)}
        fig, ax = plt.subplots(2, 2, figsize=(12, 9))
        ax[0, 0].plot(col["px"], col["py"], label="state used by the policy")
        if truth is not None and len(truth):
            ax[0, 0].plot(truth[:, 0], truth[:, 1], "--", lw=0.8, label="world truth")
        for c in track.gate_corners() if track.num_gates else []:
            ax[0, 0].plot(c[[0, 1], 0], c[[0, 1], 1], "r-", lw=3)
        ax[0, 0].set(xlabel="x (m)", ylabel="y (m)", title="trajectory (top) and gates", aspect="equal")
        ax[0, 0].legend()
        ax[0, 1].plot(col["t"], col["pz"], label="z (m)")
        ax[0, 1].plot(col["t"], col["thrust"], label="normalized thrust")
        ax[0, 1].plot(col["t"], col["phase"], ":", label="phase")
        ax[0, 1].set(xlabel="t (s)", title="altitude, thrust, phase")
        ax[0, 1].legend()
        for axis in "xyz":
            ax[1, 0].plot(col["t"], col[f"cmd_w{axis}"], label=f"setpoint w{axis}")
            ax[1, 0].plot(col["t"], col[f"w{axis}"], "--", label=f"measured w{axis}")
        ax[1, 0].set(xlabel="t (s)", ylabel="rad/s", title="body rates: setpoint vs PX4 response")
        ax[1, 0].legend(ncol=2, fontsize=7)
        ax[1, 1].plot(col["t"], col["c"], label="c (m/s^2)")
        ax[1, 1].plot(col["t"], col["gate"], label="gate index")
        ax[1, 1].set(xlabel="t (s)", title="collective thrust, gates")
        ax[1, 1].legend()
        fig.tight_layout()
        save_figure(fig, path, dpi=90)
        plt.close(fig)
        return path


def save_result(result: Any, log: FlightLog, out: str | Path, track: Track,
                truth: list[np.ndarray] | None = None) -> Any:
    out = Path(out)
    result.files |= log.save(out, track, truth)
    ulog = result.files.get("ulog")
    if ulog and Path(ulog).exists() and log.rows:  # PX4's own log of this flight: plotted over ours
        from hil.ulog import compare_with_flight
        from quadrace import ConfigError

        try:
            png = out / "ulog_vs_flight.png"
            result.ulog_compare = compare_with_flight(ulog, result.files["npz"], png, result.px4_origin_world,
                                                      track=track, race_phase=PHASE_RACE)
            result.files["ulog_png"] = str(png)
        except (ConfigError, KeyError, ValueError) as exc:
            result.notes.append(f"PX4 ULog not compared: {exc}")
    result.files["json"] = str(out / "result.json")
    _write_json(result)
    return result


def _write_json(result: Any) -> None:
    """result.json, written atomically (a kill mid-write never leaves a cut file)."""
    from acmpc.checkpoint import atomic_write_text

    atomic_write_text(result.files["json"], json.dumps(asdict(result), indent=1, default=float))


def render_flight_video(result: Any, path: str | Path, track_name: str, drone: str = "4s", fps: float = 50.0) -> None:
    """``fly --video``: the flight's recorded states (``flight.npz``) rendered after landing with the replay
    renderer (``quadrace.render``). A rendering failure (no GL context, no encoder) becomes a note and never the
    flight's error; ``result.json`` is rewritten with the video or the note."""
    from quadrace import ConfigError
    from quadrace.render import render_video

    try:
        n, wall = render_video(load_recorded(result.files["npz"]), track_name, path, fps=fps, drone=drone)
        result.files["video"] = str(path)
        result.notes.append(f"video {path}: {n} frames rendered at {n / max(wall, 1e-9):.1f} frames/s")
    except (ConfigError, RuntimeError, OSError, ImportError) as exc:
        result.notes.append(f"video not rendered ({str(exc).splitlines()[0]}); render it later: MUJOCO_GL=egl "
                            f"quadrace replay {result.files['npz']} --track {track_name} --out {path}")
    _write_json(result)


def load_recorded(path: str | Path) -> list[Replay]:
    """Recorded episodes as ``quadrace.render.Replay``: a replay file (``quadrace.render.save_replays``), a flight
    log (``flight.npz`` of ``quadrace fly``) or PX4's ULog of a flight (``px4.ulg``, placed in our world by the
    ``result.json`` beside it)."""
    from quadrace import ConfigError
    from quadrace.render import Replay, load_replays

    path = Path(path)
    if path.suffix == ".ulg":  # PX4's own log of a flight (hil.ulog): its estimate, placed in our world
        from hil.ulog import ulog_replay

        return [ulog_replay(path)]
    try:
        z = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{path}: not a replay or flight file ({exc})") from None
    if "count" in z:
        return load_replays(path)
    if {"px", "qw", "vx", "t"} <= set(z.files):  # a flight log
        col = {k: z[k] for k in z.files}
        return [Replay(col["t"] - col["t"][0], np.stack([col["px"], col["py"], col["pz"]], 1),
                       np.stack([col["qw"], col["qx"], col["qy"], col["qz"]], 1),
                       np.stack([col["vx"], col["vy"], col["vz"]], 1),
                       np.stack([col["c"], col["cmd_wx"], col["cmd_wy"], col["cmd_wz"]], 1),
                       col["gate"].astype(np.int64), label=path.parent.name)]
    raise ConfigError(f"{path}: neither a replay file (quadrace eval --video) nor a flight log (flight.npz)")


def stats_ms(ms: np.ndarray) -> dict[str, float]:
    """mean / p99 / max of a series of durations in ms (loop periods, policy steps)."""
    return {"mean": float(ms.mean()), "p99": float(np.percentile(ms, 99)), "max": float(ms.max())}


def link_summary(stats: Any, bad_fields: int) -> tuple[dict[str, Any], str | None]:
    """What the offboard link dropped (``hil.mavlink_codec.LinkStats``): garbage, foreign senders (the link is
    locked to PX4), bad fields. Returns the counters and a warning when anyone but PX4 sent datagrams."""
    counters = {"rx_msgs": stats.rx_msgs, "bad_msgs": stats.bad_msgs, "bad_bytes": stats.bad_bytes,
                "unknown_msgs": stats.unknown_msgs,
                "unknown_ids": {str(k): v for k, v in sorted(stats.unknown_ids.items())},
                "foreign_datagrams": stats.foreign_datagrams, "foreign_senders": list(stats.foreign_senders),
                "bad_fields": bad_fields}
    note = None
    if stats.foreign_datagrams:
        note = (f"offboard link dropped {stats.foreign_datagrams} datagrams from senders other than PX4: "
                f"{', '.join(stats.foreign_senders)}")
    return counters, note


def race_summary(rows: list, race_phase: int, task: Any, period: float) -> dict[str, Any]:
    """The policy phase of a flight log: the task's flight metrics (hover: hold error) and the smoothness of the
    commands [c, cmd_wx, cmd_wy, cmd_wz] (``FlightLog.COLS`` 15..18) at the control ``period`` (s)."""
    from quadrace.smoothness import command_smoothness

    race = np.array([row for row in rows if row[1] == race_phase])
    out = dict(task.flight_metrics(race[:, 2:5] if len(race) else []))
    if len(race):
        out["smoothness"] = command_smoothness(race[:, None, 15:19], period)
    return out
