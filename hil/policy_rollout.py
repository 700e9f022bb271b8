"""An exported or shipped policy flown in our world: ``ExportedController`` (the object ``fly --policy`` flies
through ``hil.policy_runner.PolicyRunner``) in the one episode loop (``acmpc.evaluate.fly_episodes``), one drone,
deterministic. ``quadrace replay NAME`` renders these episodes; they also check in closed loop that an export flies
as its run does."""

from __future__ import annotations

from hil.exported_controller import ExportedController
from quadrace.drone import load_drone
from quadrace.env import QuadRaceVectorEnv
from quadrace.track import load_track

__all__ = ["ExportedController", "exported_setup", "fly_policy_in_world"]


def fly_policy_in_world(spec: str, track: str | None = None, model: str = "realistic", episodes: int = 1,
                        seed: int = 12345, drone: str | None = None) -> tuple[list, str]:
    """(``quadrace.render.Replay`` per episode, the track's name) for ``spec`` (a shipped name or a ``.qpol``)
    flown as ``ExportedController``; ``track`` default: the one the policy was trained on (its manifest)."""
    from acmpc.evaluate import _replays, fly_episodes
    from quadrace.track import track_from_dict

    ctl = ExportedController(spec, drone=load_drone(drone) if drone else None)
    pol, path = ctl.policy, ctl.path
    trk = load_track(track) if track else track_from_dict(pol.manifest["track"], source=f"{path}:track")
    drn = load_drone(drone or pol.manifest["drone"]["name"])
    env = QuadRaceVectorEnv(trk, 1, model, drn, seed=seed)
    out = []
    for k in range(episodes):
        b = fly_episodes(env, ctl, seed + k, record=1)
        (rep,) = _replays(b.rec, b.traj, b.actions, b.result, env, 1)
        rep.label = f"{spec} on {model}"
        out.append(rep)
    return out, trk.name


def exported_setup(spec: str, track: str | None = None, aero: str | None = None, start_cube: float | None = None,
                   env_overrides: dict | None = None):
    """``quadrace eval --policy NAME``: the export and the world it flies (its own track unless ``track``; the
    realistic model unless ``aero``), as ``acmpc.evaluate.ControllerSetup``."""
    from acmpc.evaluate import ControllerSetup, start_cube_overrides

    ctl = ExportedController(spec)
    overrides = start_cube_overrides(env_overrides, start_cube)
    m = ctl.policy.manifest
    return ControllerSetup(ctl, None, track or m["track"]["name"], aero or "realistic", m["drone"]["name"], overrides)
