"""``quadrace view``: the interactive MuJoCo viewer on a track (needs a display)."""

from __future__ import annotations

import os

import numpy as np

from quadrace import ConfigError
from quadrace.drone import load_drone
from quadrace.rotations import quat_from_yaw
from quadrace.sim import Simulator
from quadrace.tasks import make_task
from quadrace.track import load_track


def view_track(track_name: str) -> None:
    track = load_track(track_name)
    if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        raise ConfigError("no display found (DISPLAY/WAYLAND_DISPLAY unset): the MuJoCo viewer needs one; "
                          "use `quadrace track show NAME --out track.png` for a headless picture")
    import mujoco.viewer

    sim = Simulator(load_drone(), track, 1, "nominal")
    start = make_task(track).start_centre()
    sim.set_state(np.array([0]), start[None], quat_from_yaw(track.start_yaw)[None])
    hover = np.array([[sim.drone.gravity, 0.0, 0.0, 0.0]])
    with mujoco.viewer.launch_passive(sim.m, sim.d) as v:
        while v.is_running():
            sim.step(hover)
            v.sync()
