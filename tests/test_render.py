"""Offscreen replays: frames show the drone where it was, replays are the recorded states, clear errors.

Rendering runs in a subprocess with MUJOCO_GL=egl (the test process keeps MUJOCO_GL=disable, see conftest); the
tests that need a GL context are skipped, with the reason, where none can be created."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from cli import main
from quadrace import ConfigError
from quadrace.render import Replay, load_replays, save_replays, write_video

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = r"""
import json
import numpy as np
from quadrace.drone import load_drone
from quadrace.render import Replay, TrackRenderer
from quadrace.track import load_track
tr = load_track("circle")
T = 60
t = np.arange(T) * 0.02
p = np.stack([np.full(T, 6.0), np.linspace(-1.0, 1.0, T), np.full(T, 2.0)], 1)
q = np.tile([1.0, 0, 0, 0], (T, 1))
rep = Replay(t, p, q, np.tile([0.0, 5.0, 0.0], (T, 1)), gate=np.full(T, 1))
hidden = Replay(t, p - [0.0, 0.0, 100.0], q, rep.v, gate=rep.gate)  # under the ground: not drawn
r = TrackRenderer(load_drone("4s"), tr, 320, 240, trail=0)
a, b, c = r.frame(rep, 30, "top"), r.frame(rep, 30, "top"), r.frame(hidden, 30, "top")
ys, xs = np.nonzero(np.any(a != c, axis=2))  # the drone's pixels
out = {"std": float(a.std()), "same": bool(np.array_equal(a, b)), "n": int(xs.size),
       "cx": float(xs.mean()) if xs.size else -1, "cy": float(ys.mean()) if ys.size else -1,
       "differs": bool(not np.array_equal(a, r.frame(rep, 0, "top"))), "shape": list(a.shape)}
for cam in ("chase", "fpv", "gate"):
    out[cam] = float(r.frame(rep, 30, cam).std())
print(json.dumps(out))
"""


def _egl(script: str) -> dict:
    env = dict(os.environ, MUJOCO_GL="egl", PYTHONPATH=str(ROOT))
    res = subprocess.run([sys.executable, "-c", script], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=300)
    if res.returncode != 0:
        if "OpenGL context" in res.stderr or "EGL" in res.stderr:
            pytest.skip(f"no EGL context on this machine: {res.stderr.strip().splitlines()[-1]}")
        raise AssertionError(res.stderr)
    return json.loads(res.stdout.strip().splitlines()[-1])


def test_frames_are_deterministic_not_uniform_and_show_the_drone_where_it_is():
    r = _egl(SCRIPT)
    assert r["shape"] == [240, 320, 3] and r["std"] > 10 and r["same"]
    assert r["n"] >= 4  # the (scaled) drone is visible from above
    # the top camera looks down at the box centre (0, 0) with +x to the right: the drone at (6, 0) m is right of
    # the centre column at the centre row
    assert r["cx"] > 160 + 20 and abs(r["cy"] - 120) < 20
    assert r["differs"]  # frame 0 (y = -1 m) differs from frame 30 (y = 0)
    assert min(r["chase"], r["fpv"], r["gate"]) > 5


def test_replay_files_round_trip_the_recorded_states(tmp_path):
    rng = np.random.default_rng(0)
    q = rng.normal(size=(20, 4))
    reps = [Replay(np.arange(20) * 0.02, rng.normal(size=(20, 3)), q / np.linalg.norm(q, axis=1, keepdims=True),
                   rng.normal(size=(20, 3)), rng.normal(size=(20, 4)), np.arange(20), "episode 0", "gate", None),
            Replay(np.arange(5) * 0.02, np.zeros((5, 3)), np.tile([1.0, 0, 0, 0], (5, 1)), np.zeros((5, 3)),
                   label="episode 1", lap_time=3.25)]
    back = load_replays(save_replays(tmp_path / "r.npz", reps, "circle"))
    for a, b in zip(reps, back, strict=True):
        for key in ("t", "p", "q", "v"):
            np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
        assert (a.label, a.crash, a.lap_time) == (b.label, b.crash, b.lap_time)
    np.testing.assert_array_equal(back[0].action, reps[0].action)
    assert back[1].action is None


def test_flight_logs_replay_and_bad_sources(tmp_path):
    from hil.flight_log import FlightLog, load_recorded
    from hil.state import VehicleState
    from quadrace.track import load_track

    log = FlightLog()
    for k in range(10):
        log.add(0.02 * k, 2, VehicleState(t=0, p=np.array([k * 0.1, 0, 1]), q=np.array([1.0, 0, 0, 0]),
                                          v=np.array([5.0, 0, 0])), np.array([9.8, 0, 0, 0]), 0.2, 1)
    log.save(tmp_path, load_track("circle"))
    reps = load_recorded(tmp_path / "flight.npz")
    assert len(reps) == 1 and reps[0].p[3, 0] == pytest.approx(0.3) and reps[0].gate[0] == 1
    res = CliRunner().invoke(main, ["replay", str(tmp_path / "flight.npz"), "--out", str(tmp_path / "x.gif")])
    assert res.exit_code == 2 and "pass --track" in res.output
    res = CliRunner().invoke(main, ["replay", str(tmp_path / "nothing"), "--out", str(tmp_path / "x.gif")])
    assert res.exit_code == 2 and "expected a run folder" in res.output
    with pytest.raises(ConfigError, match="must be .*finite"):
        Replay(np.arange(2.0), np.array([[0, 0, np.nan], [0, 0, 0]]), np.tile([1.0, 0, 0, 0], (2, 1)), np.zeros((2, 3)))


def test_no_gl_context_is_a_clear_error(tmp_path):
    """In this process MUJOCO_GL=disable (conftest): the renderer must say what to set."""
    from quadrace.drone import load_drone
    from quadrace.render import TrackRenderer
    from quadrace.track import load_track

    with pytest.raises(ConfigError, match="MUJOCO_GL=egl"):
        TrackRenderer(load_drone("4s"), load_track("circle"), 64, 48)
    res = CliRunner().invoke(main, ["replay", str(tmp_path / "r.npz"), "--out", str(tmp_path / "x.gif")])
    assert res.exit_code == 2


def test_rendering_again_without_a_display_raises_again_instead_of_aborting_python():
    """No DISPLAY and no MUJOCO_GL (a headless machine as a user finds it): every render() is the same clear
    error; a second GLFW attempt in one process would abort Python (exit 134)."""
    script = r"""
from quadrace import ConfigError
from quadrace.env import QuadRaceEnv
env = QuadRaceEnv("circle", render_mode="rgb_array")
env.reset(seed=0)
for _ in range(3):
    try:
        env.render()
    except ConfigError as exc:
        print("refused", "MUJOCO_GL=egl" in str(exc))
"""
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "MUJOCO_GL")}
    res = subprocess.run([sys.executable, "-c", script], cwd=ROOT, env=dict(env, PYTHONPATH=str(ROOT)),
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.split() == ["refused", "True"] * 3, res.stdout


def test_video_encoding_and_its_errors(tmp_path):
    imgs = [np.full((32, 48, 3), i * 20, dtype=np.uint8) for i in range(5)]
    with pytest.raises(ConfigError, match=r"\.mp4 or \.gif"):
        write_video(tmp_path / "v.avi", iter(imgs), 10)
    assert write_video(tmp_path / "v.gif", iter(imgs), 10) == 5
    assert (tmp_path / "v.gif").stat().st_size > 100
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        with pytest.raises(ConfigError, match="imageio-ffmpeg"):
            write_video(tmp_path / "v.mp4", iter(imgs), 10)
    else:
        assert write_video(tmp_path / "v.mp4", iter(imgs), 10) == 5


def test_gymnasium_rgb_array_render():
    r = _egl(r"""
import json
from quadrace.env import QuadRaceEnv
env = QuadRaceEnv("circle", render_mode="rgb_array")
env.reset(seed=0)
a = env.render()
env.step(env.action_space.sample())
b = env.render()
print(json.dumps({"shape": list(a.shape), "dtype": str(a.dtype), "std": float(a.std()), "none":
                  QuadRaceEnv("circle").render() is None}))
""")
    assert r["shape"] == [480, 640, 3] and r["dtype"] == "uint8" and r["std"] > 10 and r["none"]
