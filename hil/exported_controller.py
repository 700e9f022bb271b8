"""An export (a shipped name or a ``.qpol``) behind the one controller contract (``quadrace.controller``): the
object ``quadrace eval --policy NAME`` scores (``hil.policy_rollout.exported_setup``), ``quadrace replay NAME``
renders and ``quadrace fly --policy NAME`` flies (``hil.policy_runner.PolicyRunner``)."""

from __future__ import annotations

import numpy as np

from hil.export import load_policy
from hil.shipped import resolve
from quadrace import ConfigError
from quadrace.controller import ControlStates, ControlWorld, all_active


class ExportedController:
    """An export (shipped name or ``.qpol``) behind the one controller contract (``quadrace.controller``): the file
    a flight loads, its network, normalization, action map and MPC warm start, stepped batched over the states'
    drones (``ExportedPolicy.step_batch``; one vehicle in flight). ``drone``: refuse an export for another drone
    (``hil.export.load_policy``'s ``expect_drone``). ``control_dt``: the AC-MPC's model step (s; None for an MLP).
    ``last``: (failed, converged, iterations) (B,) of the last step."""

    name = "export"
    inputs = ("obs", "p", "q", "v", "omega", "stage")

    def __init__(self, spec: str, drone=None):
        self.spec = spec
        self.path = resolve(spec)
        self.policy = load_policy(self.path, expect_drone=drone)
        self.control_dt = None if self.policy.mpc is None else float(self.policy.mpc.dt)
        self.failures = 0
        self.world: ControlWorld | None = None
        self.last: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def describe(self) -> dict[str, str]:
        return {"policy": self.spec, "run": f"policy {self.spec}"}

    @property
    def stats(self) -> dict[str, int]:
        """Steps, MPC failures, unconverged solves and iterations since ``reset`` (``ExportedPolicy.stats``)."""
        return dict(self.policy.stats)

    def reset(self, world: ControlWorld, num: int) -> None:
        if world.track.task != self.policy.manifest["task"]:
            raise ConfigError(f"{self.spec}: a {self.policy.manifest['task']} policy cannot fly track "
                              f"{world.track.name!r} ({world.track.task})")
        self.policy.reset()
        self.policy.reset_stats()
        self.world, self.failures, self.last = world, 0, None

    def act(self, states: ControlStates, active: np.ndarray | None = None) -> np.ndarray:
        assert self.world is not None, "reset(world, num) first"
        obs = self.world.observation(states)
        a, failed, converged, iters = self.policy.step_batch(obs, states.x[:, : self.policy.nx])
        self.last = (failed, converged, iters)
        self.failures += int(failed[all_active(states, active)].sum())
        return a
