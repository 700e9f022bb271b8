"""PX4 ULogs (hil.ulog, pyulog): frames converted once, placed in our world, replayed, aligned with our log."""

import json

import numpy as np
import pytest

from hil import frames
from hil.testing import write_ulog
from hil.ulog import align_to_flight, compare_with_flight, read_ulog
from quadrace import ConfigError
from quadrace.rotations import quat_from_yaw


def _trajectory(T=400, dt=0.02):
    """A known world-frame (ENU/FLU) flight: a circle at 2 m with yaw along the velocity."""
    t = np.arange(T) * dt
    p = np.stack([3 * np.cos(t), 3 * np.sin(t), 2 + 0.0 * t], 1)
    v = np.stack([-3 * np.sin(t), 3 * np.cos(t), 0.0 * t], 1)
    q = quat_from_yaw(t + np.pi / 2)
    w = np.stack([0.1 * np.sin(3 * t), 0.2 * np.cos(2 * t), np.ones(T)], 1)
    return t, p, v, q, w


def _write(path, t, p, v, q, w, origin, t0_us=30_000_000):
    """The trajectory as PX4 logs it: local NED relative to ``origin`` (world = local + origin), FRD."""
    ts = t0_us + np.round(t * 1e6)
    ned = frames.enu_to_ned(p - origin)
    vn = frames.enu_to_ned(v)
    w_frd = frames.flu_to_frd(w)
    write_ulog(path, {
        "vehicle_local_position": {"timestamp": ts, "x": ned[:, 0], "y": ned[:, 1], "z": ned[:, 2],
                                   "vx": vn[:, 0], "vy": vn[:, 1], "vz": vn[:, 2]},
        "vehicle_attitude": {"timestamp": ts, "q": frames.quat_enu_flu_to_ned_frd(q)},
        "vehicle_angular_velocity": {"timestamp": ts, "xyz": w_frd},
        "vehicle_rates_setpoint": {"timestamp": ts, "roll": w_frd[:, 0], "pitch": w_frd[:, 1], "yaw": w_frd[:, 2],
                                   "thrust_body": np.tile([0.0, 0.0, -0.4], (len(t), 1))},
    })


def test_ulog_in_our_frames_and_world(tmp_path):
    t, p, v, q, w = _trajectory()
    origin = np.array([1.5, -2.0, 0.0])
    _write(tmp_path / "px4.ulg", t, p, v, q, w, origin)
    (tmp_path / "result.json").write_text(json.dumps({"px4_origin_world": origin.tolist()}))
    u = read_ulog(tmp_path / "px4.ulg")  # the offset comes from result.json beside it
    np.testing.assert_allclose(u.t, t, atol=1e-6)
    np.testing.assert_allclose(u.p, p, atol=1e-5)  # float32 in the log
    np.testing.assert_allclose(u.v, v, atol=1e-5)
    dots = np.abs(np.sum(u.q * q, axis=1))  # same rotation up to sign
    np.testing.assert_allclose(dots, 1.0, atol=1e-6)
    np.testing.assert_allclose(u.omega, w, atol=1e-6)
    np.testing.assert_allclose(u.omega_sp, w, atol=1e-6)
    np.testing.assert_allclose(u.thrust_sp, 0.4, atol=1e-6)


def test_replay_of_a_ulog_equals_its_states(tmp_path):
    from hil.flight_log import load_recorded

    t, p, v, q, w = _trajectory(100)
    _write(tmp_path / "px4.ulg", t, p, v, q, w, np.zeros(3))
    (rep,) = load_recorded(tmp_path / "px4.ulg")
    np.testing.assert_allclose(rep.p, p, atol=1e-5)
    np.testing.assert_allclose(rep.t, t, atol=1e-6)


def test_alignment_finds_the_clock_shift_and_the_plot_is_written(tmp_path):
    t, p, v, q, w = _trajectory()
    _write(tmp_path / "px4.ulg", t, p, v, q, w, np.zeros(3))
    shift = 1.234  # our log starts 1.234 s into PX4's
    k = int(round(shift / 0.02))
    ours = {"t": 1000.0 + t[k:] - t[k], "px": p[k:, 0], "py": p[k:, 1], "pz": p[k:, 2],
            "cmd_wx": w[k:, 0], "cmd_wy": w[k:, 1], "cmd_wz": w[k:, 2], "thrust": np.full(len(t) - k, 0.4)}
    np.savez(tmp_path / "flight.npz", **ours)
    u = read_ulog(tmp_path / "px4.ulg")
    assert align_to_flight(u, ours["t"], np.stack([ours["px"], ours["py"], ours["pz"]], 1)) == \
        pytest.approx(t[k], abs=2e-3)
    stats = compare_with_flight(tmp_path / "px4.ulg", tmp_path / "flight.npz", tmp_path / "cmp.png")
    assert stats["position_diff_mean_m"] < 0.01 and stats["rate_setpoint_diff_mean"] < 1e-3
    assert (tmp_path / "cmp.png").stat().st_size > 10_000


def test_bad_ulogs_are_clear_errors(tmp_path):
    (tmp_path / "junk.ulg").write_bytes(b"not a ulog at all")
    with pytest.raises(ConfigError, match="not a readable PX4 ULog"):
        read_ulog(tmp_path / "junk.ulg")
    write_ulog(tmp_path / "att.ulg", {"vehicle_attitude": {"timestamp": np.arange(3) * 1e4,
                                                           "q": np.tile([1.0, 0, 0, 0], (3, 1))}})
    with pytest.raises(ConfigError, match="no 'vehicle_local_position' topic"):
        read_ulog(tmp_path / "att.ulg")


def test_a_saved_flight_with_a_ulog_gets_the_comparison(tmp_path):
    from hil.flight_config import FlightResult
    from hil.flight_log import FlightLog, save_result
    from hil.state import VehicleState
    from quadrace.track import load_track

    t, p, v, q, w = _trajectory(200)
    _write(tmp_path / "px4.ulg", t, p, v, q, w, np.zeros(3))
    log = FlightLog()
    for i in range(len(t)):
        log.add(500.0 + t[i], 2, VehicleState(t=t[i], p=p[i], q=q[i], v=v[i], omega=w[i]),
                np.array([9.81, *w[i]]), 0.4, 0)
    r = FlightResult(target="px4-sitl", files={"ulog": str(tmp_path / "px4.ulg")}, px4_origin_world=[0.0, 0.0, 0.0])
    r = save_result(r, log, tmp_path / "out", load_track("circle"))
    assert r.ulog_compare["position_diff_mean_m"] < 0.01 and abs(r.ulog_compare["clock_shift_s"]) < 2e-3
    assert json.loads((tmp_path / "out" / "result.json").read_text())["files"]["ulog_png"].endswith(".png")


def _through_gates(track, speed=10.0, dt=0.004, miss_gate=None):
    """A path from the start through every gate centre of one lap at constant speed (``miss_gate``: that gate's
    centre moved 2 m sideways, outside its opening); returns t (T,), p (T, 3) and the time each centre is reached."""
    pts = [track.start_pos] + [c + (2.0 * R[:, 1] if g == miss_gate else 0.0)
                               for g, (c, R) in enumerate(zip(track.gate_pos, track.gate_rot, strict=True))]
    pts.append(track.gate_pos[-1] + track.gate_rot[-1][:, 0] * 3.0)  # on past the last gate
    seg = [np.linalg.norm(b - a) for a, b in zip(pts[:-1], pts[1:], strict=True)]
    at = np.concatenate([[0.0], np.cumsum(seg)]) / speed
    t = np.arange(0.0, at[-1], dt)
    p = np.stack([np.interp(t, at, np.array(pts)[:, k]) for k in range(3)], 1)
    return t, p, at[1:-1]


def test_px4_lap_is_timed_by_its_estimate_passing_the_gates():
    """PX4's own lap (hil.ulog.px4_lap): the crossings of a known path are found at the times it reaches each gate
    centre (interpolated inside a 4 ms sample), counted from the race start; a path that misses a gate has none."""
    from hil.ulog import UlogFlight, gate_times, px4_lap
    from quadrace.track import load_track

    track = load_track("circle")
    t, p, centres = _through_gates(track)
    t = t + 5.0  # PX4's clock: the race starts 5 s into its log
    nan = np.full((len(t), 3), np.nan)
    u = UlogFlight(t, p, nan, np.tile([1.0, 0, 0, 0], (len(t), 1)), nan, nan, np.full(len(t), np.nan), 0, "test")
    # within 1 ms of each centre: the path turns at a centre, inside one 4 ms sample
    np.testing.assert_allclose(gate_times(t, p, track, 5.0), 5.0 + centres, atol=1e-3)
    assert px4_lap(u, track, 5.0) == pytest.approx(centres[-1], abs=1e-3)
    assert px4_lap(u, track, 5.0 + centres[2] + 0.01) is None  # started after gate 2: the lap is not complete
    t_miss, p_miss, _ = _through_gates(track, miss_gate=3)
    n = len(t_miss)
    u_miss = UlogFlight(t_miss, p_miss, nan[:1].repeat(n, 0), u.q[:1].repeat(n, 0), nan[:1].repeat(n, 0),
                        nan[:1].repeat(n, 0), np.full(n, np.nan), 0, "test")
    assert len(gate_times(t_miss, p_miss, track, 0.0)) == 3 and px4_lap(u_miss, track, 0.0) is None
