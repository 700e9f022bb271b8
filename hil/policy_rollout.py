"""An exported or shipped policy flown in our world through the flight runtime's own ``PolicyRunner``: the same
``act(state)`` call, observation and MPC warm start as on PX4, one drone, deterministic. ``quadrace replay NAME``
renders these episodes; they also check in closed loop that an export flies as its run does."""

from __future__ import annotations

import numpy as np

from hil.policy_runner import PolicyRunner
from hil.state import VehicleState
from quadrace.drone import load_drone
from quadrace.env import QuadRaceVectorEnv
from quadrace.track import load_track


class RunnerController:
    """The flight runtime's ``PolicyRunner`` (one vehicle) behind the one controller contract
    (``quadrace.controller``), so ``acmpc.evaluate.fly_episodes`` (the one episode loop) flies it."""

    name = "runner"
    inputs = ("p", "q", "v", "omega", "t")
    control_dt = None

    def __init__(self, runner: PolicyRunner):
        self.runner, self.failures = runner, 0

    def reset(self, world, num: int) -> None:
        self.runner.reset()
        self.failures = 0

    def act(self, states, active: np.ndarray | None = None) -> np.ndarray:
        x = states.x[0]
        a = self.runner.act(VehicleState(t=float(states.t[0]), p=x[:3], q=x[3:7], v=x[7:10], omega=x[10:13]))
        self.failures += int(not self.runner.solver_ok)
        return a[None]


def fly_policy_in_world(spec: str, track: str | None = None, model: str = "realistic", episodes: int = 1,
                        seed: int = 12345, drone: str | None = None) -> tuple[list, str]:
    """(``quadrace.render.Replay`` per episode, the track's name) for ``spec`` (a shipped name or a ``.qpol``)
    flown through ``PolicyRunner``; ``track`` default: the one the policy was trained on (its manifest)."""
    from acmpc.evaluate import _replays, fly_episodes
    from hil.export import load_policy
    from hil.shipped import resolve
    from quadrace.track import track_from_dict

    path = resolve(spec)
    pol = load_policy(path)
    trk = load_track(track) if track else track_from_dict(pol.manifest["track"], source=f"{path}:track")
    drn = load_drone(drone or pol.manifest["drone"]["name"])
    ctl = RunnerController(PolicyRunner(path, drn, trk))
    env = QuadRaceVectorEnv(trk, 1, model, drn, seed=seed)
    out = []
    for k in range(episodes):
        b = fly_episodes(env, ctl, seed + k, record=1)
        (rep,) = _replays(b.rec, b.traj, b.actions, b.result, env, 1)
        rep.label = f"{spec} on {model}"
        out.append(rep)
    return out, trk.name


class ExportedController:
    """An export (shipped name or ``.qpol``) behind the one controller contract (``quadrace.controller``): the file
    a flight loads, its network, normalization, action map and MPC warm start, stepped batched over the states'
    drones (``ExportedPolicy.step_batch``; one vehicle in flight). ``drone``: refuse an export for another drone
    (``hil.export.load_policy``'s ``expect_drone``). ``control_dt``: the AC-MPC's model step (s; None for an MLP).
    ``last``: (failed, converged, iterations) (B,) of the last step."""

    name = "export"
    inputs = ("obs", "p", "q", "v", "omega", "stage")

    def __init__(self, spec: str, drone=None):
        from hil.export import load_policy
        from hil.shipped import resolve

        self.spec = spec
        self.path = resolve(spec)
        self.policy = load_policy(self.path, expect_drone=drone)
        self.control_dt = None if self.policy.mpc is None else float(self.policy.mpc.dt)
        self.failures = 0
        self.world = None
        self.last: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    @property
    def stats(self) -> dict[str, int]:
        """Steps, MPC failures, unconverged solves and iterations since ``reset`` (``ExportedPolicy.stats``)."""
        return dict(self.policy.stats)

    def reset(self, world, num: int) -> None:
        from quadrace import ConfigError

        if world.track.task != self.policy.manifest["task"]:
            raise ConfigError(f"{self.spec}: a {self.policy.manifest['task']} policy cannot fly track "
                              f"{world.track.name!r} ({world.track.task})")
        self.policy.reset()
        self.policy.reset_stats()
        self.world, self.failures, self.last = world, 0, None

    def act(self, states, active: np.ndarray | None = None) -> np.ndarray:
        from quadrace.controller import all_active

        assert self.world is not None, "reset(world, num) first"
        obs = self.world.observation(states)
        a, failed, converged, iters = self.policy.step_batch(obs, states.x[:, : self.policy.nx])
        self.last = (failed, converged, iters)
        self.failures += int(failed[all_active(states, active)].sum())
        return a


def exported_setup(spec: str, track: str | None = None, aero: str | None = None, start_cube: float | None = None,
                   env_overrides: dict | None = None):
    """``quadrace eval --policy NAME``: the export and the world it flies (its own track unless ``track``; the
    realistic model unless ``aero``), as ``acmpc.evaluate.ControllerSetup``."""
    from acmpc.evaluate import ControllerSetup, start_cube_overrides

    ctl = ExportedController(spec)
    overrides = start_cube_overrides(env_overrides, start_cube)
    m = ctl.policy.manifest
    return ControllerSetup(ctl, None, track or m["track"]["name"], aero or "realistic", m["drone"]["name"], overrides)
