"""Every controller the evaluation harness can fly, behind the one contract of ``quadrace.controller``.

``reset(world, num)`` once the world's ``num`` episodes have started; ``act(states, active (num,) bool | None) ->
(num, 4)`` the world action [c (m/s^2), wx, wy, wz (rad/s)] from ``ControlStates`` (state (num, 13), episode
time, task stage); ``failures`` counts solver failures on active drones (MPC-based controllers; they fall back
to the solver's clamped warm start, and the env replaces anything non-finite by hover). Eval, studies, replay,
view and fly call these same objects (``acmpc.evaluate.fly_episodes`` builds the states from its env,
``hil.policy_runner.PolicyRunner`` from the vehicle estimate).

Their names and factories: ``acmpc.controller_registry``.

- ``PolicyController``: a trained AC-MPC / AC-MLP actor, deterministic (the policy mean).
- ``TrackingController``: the tracking MPC (``acmpc.baselines.tracking_mpc``) on a reference, optionally with
  the L1 element (``acmpc.baselines.l1_adaptive``) on its collective thrust ("l1mpc"). Each drone's reference
  clock is its own episode time (``states.t``).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from acmpc.baselines.l1_adaptive import L1Settings
from acmpc.baselines.l1_mpc import L1MPC
from acmpc.baselines.reference import Reference
from acmpc.baselines.tracking_mpc import TrackingMPC, TrackingSettings
from acmpc.normalizer import RunningMeanStd
from acmpc.policy import ActionScale, ActorCritic, shift_warm_start, state_size
from quadrace.controller import Controller, ControlStates, ControlWorld, all_active

__all__ = ["Controller", "PolicyController", "TrackingController", "policy_controller", "tracking_controller"]


class PolicyController:
    """A trained actor (``acmpc.ppo``): normalizes the task observation as in training, flies the mean action.

    The action map is the one of the training env (a policy's normalized action means what it meant in
    training), so an evaluation env with other rate limits clips the commands instead of rescaling them.
    ``control_dt``: the training env's control period (s)."""

    inputs = ("obs", "p", "q", "v", "omega", "stage")

    def __init__(self, cfg, agent: ActorCritic, norm: RunningMeanStd):
        from acmpc.build import make_env

        self.cfg, self.agent, self.norm = cfg, agent, norm
        self.name = cfg.agent
        self.failures = 0
        self._u_prev = None
        self.world: ControlWorld | None = None
        train_env = make_env(cfg, num_envs=1, for_eval=True)
        self.scale = ActionScale.for_env(train_env)
        self.control_dt = float(train_env.sim.control_dt)

    def reset(self, world: ControlWorld, num: int) -> None:
        self.world = world
        self.nx = state_size(self.agent.actor)
        self._u_prev = self.agent.actor.hover_u(num) if self.cfg.agent == "acmpc" else None
        self.failures = 0

    @torch.no_grad()
    def act(self, states: ControlStates, active: np.ndarray | None = None) -> np.ndarray:
        assert self.world is not None, "reset(world, num) first"
        obs = self.world.observation(states)
        obs_n = self.norm.normalize(obs) if self.cfg.normalize_obs else obs
        x = torch.as_tensor(states.x[:, : self.nx], dtype=torch.float32)
        out = self.agent.actor(torch.as_tensor(obs_n), x, self._u_prev)
        if self._u_prev is not None:
            self.failures += int(out.failed[torch.as_tensor(all_active(states, active))].sum())
            self._u_prev = shift_warm_start(out.u)
        return self.scale.to_physical(out.mean.numpy())


class TrackingController:
    """Tracking MPC (``l1=None``: "mpc") or L1-MPC (``l1``: its settings) on ``reference``
    (``acmpc.baselines.l1_mpc.L1MPC``, rebuilt for each ``reset``: num drones at the world's control period).
    ``source`` names the reference in the refusal of another track or drone."""

    inputs = ("p", "q", "v", "omega", "t")
    control_dt = None  # the MPC is built for the world's period at reset

    def __init__(self, reference: Reference, settings: TrackingSettings | None = None,
                 l1: L1Settings | None = None, source: str = "reference"):
        self.ref, self.settings, self.l1_settings = reference, settings or TrackingSettings(), l1
        self.source = source
        self.name = "mpc" if l1 is None else "l1mpc"
        self.failures = 0
        self.ctl: L1MPC | None = None

    def describe(self) -> dict:
        """The reference's lap time and the tracking settings flown (an evaluation summary's fields)."""
        s = self.settings
        d = {"reference_lap_time": self.ref.meta.get("lap_time"), "mpc_lead": [s.thrust_lead, s.rate_lead],
             "mpc_model": s.model, "mpc_clock": s.clock, "mpc_coast": s.coast}
        if self.l1_settings is not None:
            d["l1"] = dataclasses.asdict(self.l1_settings)
        return d

    @property
    def mpc(self) -> TrackingMPC | None:
        return None if self.ctl is None else self.ctl.mpc

    @property
    def stats(self) -> dict[str, int]:
        """The tracking MPC's counters since ``reset`` (``TrackingMPC.stats``)."""
        return {} if self.ctl is None else dict(self.ctl.mpc.stats)

    def reset(self, world: ControlWorld, num: int) -> None:
        self.ref.check_matches(world.track, world.drone, source=self.source)
        self.ctl = L1MPC(self.ref, world.drone, num, world.control_dt, self.settings, self.l1_settings)
        self.failures = 0

    def act(self, states: ControlStates, active: np.ndarray | None = None) -> np.ndarray:
        assert self.ctl is not None, "reset(world, num) first"
        a, failed = self.ctl.act(states.x, states.t, rows=active)
        self.failures += failed
        return a


def policy_controller(name: str, run) -> tuple[PolicyController, object]:
    """The factory of the learned controllers (``acmpc.controller_registry``): the policy of run folder ``run``,
    refused when the run trained another agent than ``name``. Returns (controller, its TrainConfig)."""
    from acmpc.build import load_run
    from quadrace import ConfigError

    cfg, agent, norm = load_run(run)
    if cfg.agent != name:
        raise ConfigError(f"{run}: the run is an {cfg.agent} policy, not {name}")
    return PolicyController(cfg, agent, norm), cfg


def tracking_controller(name: str, reference: Reference, settings: TrackingSettings | None = None,
                        l1: L1Settings | None = None, source: str = "reference") -> TrackingController:
    """The factory of "mpc" (``l1`` refused) and "l1mpc" (``l1``, default ``L1Settings()``) for
    ``acmpc.controller_registry``."""
    from quadrace import ConfigError

    if name == "mpc" and l1 is not None:
        raise ConfigError("L1 settings are for controller 'l1mpc', not 'mpc'")
    return TrackingController(reference, settings, (l1 or L1Settings()) if name == "l1mpc" else None, source)
