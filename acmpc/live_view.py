"""``quadrace view --policy RUN`` (or ``--controller mpc|l1mpc --reference F``): MuJoCo's interactive viewer
with a controller flying one drone live, in real time.

Keys (in the viewer window): space pause / resume, backspace or R a new episode, + / - twice / half the speed
(1/16 .. 8x real time). Every finished episode prints its result (gates, lap time, crash) to the terminal.
The stepping is :class:`LiveSession` (no window needed; tested headless); :func:`run_viewer` only paces it and
draws. Needs a display (``DISPLAY`` / ``WAYLAND_DISPLAY``).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from quadrace import ConfigError
from quadrace.controller import ControlStates, ControlWorld
from quadrace.env import CRASH_NAMES

KEY_SPACE, KEY_BACKSPACE, KEY_R = 32, 259, 82  # GLFW key codes, as mujoco.viewer's key_callback gets them
KEYS_FASTER, KEYS_SLOWER = (61, 334), (45, 333)  # '=' / '+' (keypad), '-' (and keypad)
SPEEDS = (1 / 16, 1 / 8, 1 / 4, 1 / 2, 1.0, 2.0, 4.0, 8.0)


class LiveSession:
    """One drone of ``env`` (a 1-drone ``QuadRaceVectorEnv``) flown by ``controller`` (a
    ``quadrace.controller.Controller``, as ``acmpc.evaluate.fly_episodes`` flies it)."""

    def __init__(self, env: Any, controller: Any, seed: int = 0, echo: Callable[[str], None] = print):
        if env.num_envs != 1:
            raise ValueError(f"the live viewer flies one drone, the env has {env.num_envs}")
        self.env, self.controller, self.seed, self.echo = env, controller, seed, echo
        self.paused, self.speed_idx = False, SPEEDS.index(1.0)
        self.episodes: list[dict[str, Any]] = []
        self._debt = 0.0  # s of simulated time owed to the wall clock
        self.reset()

    @property
    def speed(self) -> float:
        return SPEEDS[self.speed_idx]

    def reset(self) -> None:
        """A new episode from a fresh start (seed + episode count)."""
        self.env.reset(seed=self.seed + len(self.episodes))
        self.controller.reset(ControlWorld.of_env(self.env), 1)
        self.t = 0.0

    def key(self, code: int) -> None:
        if code == KEY_SPACE:
            self.paused = not self.paused
        elif code in (KEY_BACKSPACE, KEY_R):
            self.reset()
        elif code in KEYS_FASTER:
            self.speed_idx = min(self.speed_idx + 1, len(SPEEDS) - 1)
        elif code in KEYS_SLOWER:
            self.speed_idx = max(self.speed_idx - 1, 0)

    def due(self, wall_dt: float) -> int:
        """Control steps to run for ``wall_dt`` seconds of wall time at the current speed (none while paused)."""
        if self.paused:
            self._debt = 0.0
            return 0
        self._debt += wall_dt * self.speed
        n = int(self._debt / self.env.sim.control_dt)
        self._debt -= n * self.env.sim.control_dt
        return min(n, 50)  # a stalled window does not make the drone jump a whole second

    def advance(self, steps: int) -> None:
        """``steps`` control steps; a finished episode is reported and the next one starts."""
        active = np.ones(1, dtype=bool)
        for _ in range(steps):
            action = self.controller.act(ControlStates.of_env(self.env), active)
            _, _, term, trunc, info = self.env.step(action)
            self.t += self.env.sim.control_dt
            if term[0] or trunc[0]:
                self._report(info)
                self.reset()  # the env already auto-reset; this also resets the controller's warm start

    def _report(self, info: dict[str, Any]) -> None:
        ep = {"episode": len(self.episodes) + 1, "gates": int(info["gates_passed"][0]),
              "success": bool(info["success"][0]), "time_s": round(self.t, 2),
              "lap_time": float(info["lap_time"][0]) if bool(info["success"][0]) else None,
              "crash": CRASH_NAMES.get(int(info["crash_reason"][0]), str(int(info["crash_reason"][0])))}
        if ep["crash"] == "none" and not ep["success"]:
            ep["crash"] = "time limit"
        self.episodes.append(ep)
        lap = f", lap {ep['lap_time']:.2f} s" if ep["lap_time"] is not None else ""
        self.echo(f"episode {ep['episode']}: {ep['gates']} gates in {ep['time_s']:.2f} s{lap}, "
                  f"end: {'success' if ep['success'] else ep['crash']}")


def run_viewer(session: LiveSession) -> None:
    """Open the viewer on the session's world and fly it in real time until the window closes."""
    if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        raise ConfigError("no display found (DISPLAY/WAYLAND_DISPLAY unset): the MuJoCo viewer needs one; "
                          "headless, render a video instead: MUJOCO_GL=egl quadrace replay RUN --out lap.mp4")
    import mujoco.viewer

    sim = session.env.sim
    with mujoco.viewer.launch_passive(sim.m, sim.d, key_callback=session.key) as v:
        last = time.perf_counter()
        while v.is_running():
            now = time.perf_counter()
            session.advance(session.due(now - last))
            last = now
            v.sync()
            time.sleep(max(0.0, sim.control_dt - (time.perf_counter() - now)))
