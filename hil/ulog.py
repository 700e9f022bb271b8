"""PX4's own record of a flight (its ULog, read with pyulog) in our frames, beside our flight log.

``read_ulog`` gives PX4's estimate (``vehicle_local_position``, ``vehicle_attitude``), its measured body rates
(``vehicle_angular_velocity``) and the rate / thrust setpoints it flew (``vehicle_rates_setpoint``), converted
once through ``hil.frames`` (PX4: world NED, body FRD -> ours: world ENU, body FLU; quaternions w-x-y-z) and
resampled onto the local-position clock. PX4's local frame is placed in our world by ``world_offset`` (world =
local + offset: the flight's ``result.json`` ``px4_origin_world``), so ``quadrace replay px4.ulg`` renders it on
the track and ``compare_with_flight`` plots it over our own log (``ulog_vs_flight.png``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hil import frames
from quadrace import ConfigError
from quadrace.atomic import save_figure
from quadrace.extras import import_extra

TOPICS = ("vehicle_local_position", "vehicle_attitude", "vehicle_angular_velocity", "vehicle_rates_setpoint")


@dataclass
class UlogFlight:
    """PX4's view of a flight on one clock: t (T,) s since the first local-position sample; p, v (T, 3) world
    ENU m, m/s; q (T, 4) body FLU -> world ENU; omega (T, 3) measured body rates FLU rad/s; omega_sp (T, 3) rate
    setpoint FLU rad/s and thrust_sp (T,) normalized collective (0..1) where the log has them (else NaN)."""

    t: np.ndarray
    p: np.ndarray
    v: np.ndarray
    q: np.ndarray
    omega: np.ndarray
    omega_sp: np.ndarray
    thrust_sp: np.ndarray
    t0_us: int  # PX4 boot time of t = 0, us
    source: str


def _series(data: dict, prefix: str, n: int) -> np.ndarray:
    """A logged array field (pyulog names its elements ``q[0]``, ``q[1]``, ...) as (S, n) floats."""
    return np.stack([np.asarray(data[f"{prefix}[{i}]"], dtype=float) for i in range(n)], axis=1)


def _resample(t_src: np.ndarray, values: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Linear interpolation of (S, k) values onto t (T,); NaN outside the source's time span."""
    return np.stack([np.interp(t, t_src, values[:, j], left=np.nan, right=np.nan) for j in range(values.shape[1])], 1)


def read_ulog(path: str | Path, world_offset: np.ndarray | None = None) -> UlogFlight:
    """PX4's ULog ``path`` -> ``UlogFlight``. ``world_offset`` (3,) m: default the ``px4_origin_world`` of a
    ``result.json`` beside the file, else zeros."""
    ULog = import_extra("pyulog", "reading PX4's ULog").ULog

    path = Path(path)
    try:
        log = ULog(str(path), message_name_filter_list=list(TOPICS))
    except Exception as exc:  # pyulog raises plain Exceptions for a bad header / truncated definitions
        raise ConfigError(f"{path}: not a readable PX4 ULog ({exc})") from None
    data = {d.name: d.data for d in log.data_list if d.multi_id == 0}
    for needed in ("vehicle_local_position", "vehicle_attitude"):
        if needed not in data:
            raise ConfigError(f"{path}: the ULog has no '{needed}' topic (logged: {', '.join(sorted(data)) or 'none'})")
    if world_offset is None:
        world_offset = _offset_beside(path)
    lp, att = data["vehicle_local_position"], data["vehicle_attitude"]
    t_us = np.asarray(lp["timestamp"], dtype=np.int64)
    t = (t_us - t_us[0]) * 1e-6
    p = frames.ned_to_enu(np.stack([lp["x"], lp["y"], lp["z"]], 1)) + np.asarray(world_offset, dtype=float)
    v = frames.ned_to_enu(np.stack([lp["vx"], lp["vy"], lp["vz"]], 1))
    t_att = (np.asarray(att["timestamp"], dtype=np.int64) - t_us[0]) * 1e-6
    q_ned = _resample(t_att, _series(att, "q", 4), t)
    q_ned = np.where(np.isnan(q_ned), np.array([1.0, 0.0, 0.0, 0.0]), q_ned)  # before the first attitude sample
    q = frames.quat_ned_frd_to_enu_flu(q_ned)
    nan3 = np.full((len(t), 3), np.nan)
    omega, omega_sp, thrust_sp = nan3, nan3.copy(), np.full(len(t), np.nan)
    if "vehicle_angular_velocity" in data:
        av = data["vehicle_angular_velocity"]
        omega = frames.frd_to_flu(_resample((np.asarray(av["timestamp"], dtype=np.int64) - t_us[0]) * 1e-6,
                                            _series(av, "xyz", 3), t))
    if "vehicle_rates_setpoint" in data:
        sp = data["vehicle_rates_setpoint"]
        t_sp = (np.asarray(sp["timestamp"], dtype=np.int64) - t_us[0]) * 1e-6
        omega_sp = frames.frd_to_flu(_resample(t_sp, np.stack([sp["roll"], sp["pitch"], sp["yaw"]], 1), t))
        thrust_sp = -_resample(t_sp, np.asarray(sp["thrust_body[2]"], dtype=float)[:, None], t)[:, 0]  # FRD z: -up
    return UlogFlight(t, p, v, q, omega, omega_sp, thrust_sp, int(t_us[0]), str(path))


def _offset_beside(path: Path) -> np.ndarray:
    result = path.parent / "result.json"
    if result.exists():
        off = json.loads(result.read_text()).get("px4_origin_world")
        if off is not None:
            return np.asarray(off, dtype=float)
    return np.zeros(3)


def ulog_replay(path: str | Path):
    """``quadrace replay px4.ulg``: PX4's estimated trajectory as a ``quadrace.render.Replay``."""
    from quadrace.render import Replay

    u = read_ulog(path)
    return Replay(u.t, u.p, u.q, u.v, label=f"PX4 ULog {Path(path).name}")


def align_to_flight(u: UlogFlight, t_flight: np.ndarray, p_flight: np.ndarray) -> float:
    """Shift (s) that puts the ULog's clock on the flight log's: argmin over shifts of the mean distance between
    our state's positions and PX4's (a coarse 20 ms grid over the whole overlap, then a 1 ms refinement)."""
    tf = t_flight - t_flight[0]

    def cost(shift: float) -> float:
        pu = _resample(u.t, u.p, tf + shift)
        ok = ~np.isnan(pu[:, 0])
        return float(np.mean(np.linalg.norm(pu[ok] - p_flight[ok], axis=1))) if ok.sum() > 10 else np.inf

    span = max(u.t[-1], tf[-1])
    coarse = np.arange(-span, span, 0.02)
    best = coarse[int(np.argmin([cost(s) for s in coarse]))]
    fine = np.arange(best - 0.02, best + 0.02, 0.001)
    return float(fine[int(np.argmin([cost(s) for s in fine]))])


def gate_times(t: np.ndarray, p: np.ndarray, track, t_start: float) -> list[float]:
    """Times (s, on ``t``'s clock) at which the path ``p`` (T, 3) world m passes the track's gates in flying order,
    from ``t_start`` on: each crossing of the next gate's opening, interpolated inside the sample interval (the
    world's pass test, ``Track.crossed``). Stops at the first gate not passed."""
    times: list[float] = []
    k0 = int(np.searchsorted(t, t_start))
    g = 0
    for k in range(max(k0, 1), len(t)):
        if g >= track.total_gates or not (np.isfinite(p[k - 1]).all() and np.isfinite(p[k]).all()):
            continue
        if bool(track.crossed(np.array([g]), p[k - 1][None], p[k][None])[0]):
            c, R = track.gate_pos[g % track.num_gates], track.gate_rot[g % track.num_gates]
            a, b = float(R[:, 0] @ (p[k - 1] - c)), float(R[:, 0] @ (p[k] - c))  # signed distance to the plane
            times.append(float(t[k - 1] + (t[k] - t[k - 1]) * (-a / (b - a))))
            g += 1
    return times


def px4_lap(u: UlogFlight, track, race_start_ulog: float) -> float | None:
    """PX4's own lap (s): from the race start (on the ULog's clock) to its estimate's pass of the first lap's last
    gate; None if its estimate did not pass every gate of that lap."""
    if track.num_gates == 0:
        return None
    times = gate_times(u.t, u.p, track, race_start_ulog)
    return times[track.num_gates - 1] - race_start_ulog if len(times) >= track.num_gates else None


def compare_with_flight(ulog_path: str | Path, flight_npz: str | Path, out_png: str | Path,
                        world_offset: np.ndarray | None = None, track=None,
                        race_phase: int | None = None) -> dict[str, float]:
    """Plot PX4's log over ours (positions, body rates: our setpoint, PX4's setpoint, PX4's measurement; thrust)
    after aligning the clocks; returns the alignment and the mean position / rate differences. With ``track`` and
    ``race_phase`` (the flight log's phase code of the race): ``px4_lap_s``, the lap PX4's own estimate flew from
    our race start (``px4_lap``), beside our lap on the simulation clock."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    u = read_ulog(ulog_path, world_offset)
    with np.load(flight_npz, allow_pickle=False) as z:
        col = {k: z[k] for k in z.files}
    tf = col["t"] - col["t"][0]
    pf = np.stack([col["px"], col["py"], col["pz"]], 1)
    shift = align_to_flight(u, col["t"], pf)
    pu = _resample(u.t, u.p, tf + shift)
    ok = ~np.isnan(pu[:, 0])
    su = _resample(u.t, u.omega_sp, tf + shift)
    ours_sp = np.stack([col["cmd_wx"], col["cmd_wy"], col["cmd_wz"]], 1)
    ok_sp = ok & ~np.isnan(su[:, 0])
    stats = {"clock_shift_s": shift, "position_diff_mean_m": float(np.mean(np.linalg.norm(pu[ok] - pf[ok], axis=1))),
             "rate_setpoint_diff_mean": float(np.mean(np.abs(su[ok_sp] - ours_sp[ok_sp]))) if ok_sp.any() else None}
    if track is not None and race_phase is not None and "phase" in col:
        racing = np.flatnonzero(col["phase"] == race_phase)
        stats["px4_lap_s"] = px4_lap(u, track, float(tf[racing[0]] + shift)) if racing.size else None
    fig, ax = plt.subplots(3, 3, figsize=(13, 8), sharex=True)
    for k, name in enumerate("xyz"):
        ax[0, k].plot(tf, pf[:, k], label="our state")
        ax[0, k].plot(u.t - shift, u.p[:, k], "--", label="PX4 estimate (ULog)")
        ax[0, k].set_ylabel(f"p{name} (m)")
        ax[1, k].plot(tf, ours_sp[:, k], label="our setpoint")
        ax[1, k].plot(u.t - shift, u.omega_sp[:, k], "--", label="PX4 setpoint (ULog)")
        ax[1, k].plot(u.t - shift, u.omega[:, k], ":", label="PX4 measured")
        ax[1, k].set_ylabel(f"omega {name} FLU (rad/s)")
    ax[2, 0].plot(u.t - shift, u.thrust_sp, label="PX4 thrust setpoint (0..1)")
    if "thrust" in col:
        ax[2, 0].plot(tf, col["thrust"], "--", label="our thrust (0..1)")
    ax[2, 0].set_ylabel("thrust")
    ax[2, 1].plot(tf[ok], np.linalg.norm(pu[ok] - pf[ok], axis=1))
    ax[2, 1].set_ylabel("|p ours - p PX4| (m)")
    ax[2, 2].axis("off")
    ax[0, 0].legend(fontsize=7)
    ax[1, 0].legend(fontsize=7)
    ax[2, 0].legend(fontsize=7)
    for a in ax[-1, :2]:
        a.set_xlabel("flight time (s)")
    fig.suptitle(f"{Path(ulog_path).name} vs {Path(flight_npz).name}: clock shift {shift:.3f} s, "
                 f"mean position difference {stats['position_diff_mean_m']:.3f} m")
    fig.tight_layout()
    save_figure(fig, out_png, dpi=90)
    plt.close(fig)
    return stats
