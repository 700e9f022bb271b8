"""`quadrace fly --video`: the flight log rendered after landing; a rendering failure is a note, not an error."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = r"""
import json, sys
import numpy as np
from hil.flight_config import FlightResult, PHASE_RACE
from hil.flight_log import FlightLog, render_flight_video, save_result
from hil.state import VehicleState
from quadrace.track import load_track

out = sys.argv[1]
log = FlightLog()
for k in range(40):  # 0.8 s along y at 2 m altitude
    s = VehicleState(t=0.02 * k, p=np.array([6.0, -1.0 + 0.05 * k, 2.0]), q=np.array([1.0, 0, 0, 0]),
                     v=np.array([0.0, 2.5, 0.0]), omega=np.zeros(3))
    log.add(s.t, PHASE_RACE, s, np.array([9.81, 0.0, 0.0, 0.0]), 0.3, 1)
r = save_result(FlightResult(target="px4-sitl"), log, out, load_track("circle"))
render_flight_video(r, out + "/flight.gif", "circle")
print(json.dumps({"files": r.files, "notes": r.notes}))
"""


def _run(tmp_path, gl: str) -> dict:
    env = dict(os.environ, MUJOCO_GL=gl, PYTHONPATH=str(ROOT))
    res = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path)], cwd=ROOT, env=env, capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


def test_no_gl_context_keeps_the_flight_and_says_how_to_render_later(tmp_path):
    r = _run(tmp_path, "disable")
    assert "video" not in r["files"] and Path(r["files"]["npz"]).exists()
    assert any(n.startswith("video not rendered") and "quadrace replay" in n for n in r["notes"])
    saved = json.loads((tmp_path / "result.json").read_text())
    assert saved["notes"] == r["notes"]  # result.json rewritten with the note


def test_flight_video_is_rendered_from_the_log(tmp_path):
    r = _run(tmp_path, "egl")
    if "video" not in r["files"]:
        pytest.skip(f"no EGL context here: {r['notes']}")
    import imageio.v3 as iio

    frames = iio.imread(r["files"]["video"])
    assert frames.shape[0] == 40 and frames.std() > 5  # one frame per logged tick at 50 fps, not uniform
    assert json.loads((tmp_path / "result.json").read_text())["files"]["video"] == r["files"]["video"]


def test_video_argument_is_checked():
    from hil.fly import FlyArgs
    from quadrace import ConfigError

    with pytest.raises(ConfigError, match="--video must name a .mp4 or .gif"):
        FlyArgs(hil="px4-sitl", video="lap.avi").validate()
    for ok in ("lap.gif", "lap.mp4"):
        FlyArgs(hil="px4-sitl", video=ok).validate()  # raises on a refused name
