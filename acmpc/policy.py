"""Actors and critic.

- ``MLPActor`` (AC-MLP): obs -> MLP -> location of the action distribution over the normalized action.
- ``MPCActor`` (AC-MPC): obs -> CostMap (C_t, c_t) -> DiffMPC (differentiable iLQR) -> first input mapped to
  the world's action -> location of the action distribution. The deployed (deterministic) action is the MPC
  output itself.
- The distribution (squashed Gaussian by default) is in ``acmpc.distributions``.
- ``Critic``: obs -> MLP -> V.

Actions: the env takes physical [c (m/s^2), wx, wy, wz (rad/s)]; the policy works in a normalized space
a_n in [-1, 1] per axis, 0 = hover (``ActionScale``). Exploration noise is added there.

The MPC runs in a drone-centred frame: positions in x0 are zero (the dynamics are translation invariant), so a
cost map that sees only relative observations (gate corners relative to the drone) can place targets.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from acmpc.costmap import CostMap, mlp
from acmpc.distributions import ActionDistribution, loc_from_action, squash_action
from quadrace.drone import DroneParams
from quadrace.rate_controller import rate_loop_lead


@dataclass(frozen=True)
class ActionScale:
    """Piecewise-linear map between the normalized action a_n in [-1, 1]^4 and physical [c, wx, wy, wz].

    a_n = 0 is the hover command ``centre`` (c = g, zero rates), a_n = +-1 the bounds, so an untrained policy
    starts near hover instead of at mid-range thrust (2.3 g for the 4s drone).
    """

    low: np.ndarray  # (4,) physical lower bounds
    high: np.ndarray  # (4,)
    centre: np.ndarray  # (4,) physical action at a_n = 0

    def to_physical(self, a_norm: np.ndarray) -> np.ndarray:
        a = np.clip(a_norm, -1.0, 1.0)
        return self.centre + np.where(a >= 0, a * (self.high - self.centre), a * (self.centre - self.low))

    def to_normalized_t(self, a: torch.Tensor) -> torch.Tensor:
        c = torch.as_tensor(self.centre, dtype=a.dtype)
        up = torch.as_tensor(self.high - self.centre, dtype=a.dtype)
        down = torch.as_tensor(self.centre - self.low, dtype=a.dtype)
        return torch.where(a >= c, (a - c) / up, (a - c) / down)

    @classmethod
    def for_env(cls, env) -> ActionScale:
        return cls(env.action_low.copy(), env.action_high.copy(), env.hover_action.copy())


@dataclass
class ActorOutput:
    mean: torch.Tensor  # (B, 4) deterministic normalized action in [-1, 1] (what eval and flight use)
    loc: torch.Tensor | None = None  # (B, 4) pre-squash location of the action distribution (None = mean)
    u: torch.Tensor | None = None  # (N, B, nu) MPC inputs
    x: torch.Tensor | None = None  # (N, B, nx) MPC predicted states (drone-centred frame)
    failed: torch.Tensor | None = None  # (B,) MPC failure flags
    iters: torch.Tensor | None = None
    converged: torch.Tensor | None = None  # (B,) the solver's convergence test held at the returned iterate
    active: torch.Tensor | None = None  # (N, B, nu) bool MPC inputs held at a bound (the gradient's active set)


def centre_state(x0: torch.Tensor) -> torch.Tensor:
    """Drone-centred MPC state: a copy of x0 (B, nx) with the positions x0[:, :3] set to zero."""
    x0 = x0.clone()
    x0[:, :3] = 0.0
    return x0


def shift_warm_start(u: torch.Tensor) -> torch.Tensor:
    """Next step's MPC warm start from this step's solution u (N, B, nu): drop stage 0, repeat the last stage
    (the one shift used by the trainer, the evaluation and the flight runtime)."""
    return torch.cat([u[1:], u[-1:]], dim=0).float()


RATE_MAPS = ("predicted", "rate_loop_inverse")


def mpc_action(kind: str, u: torch.Tensor, x: torch.Tensor, mass: float,
               rate_lead: torch.Tensor | None = None) -> torch.Tensor:
    """Physical action [c (m/s^2), wx, wy, wz (rad/s)] (B, 4) from an MPC solution u (N, B, nu), x (N, B, nx).

    rotor: c = sum(u_0) / m, rates = the predicted body rates one step ahead x[1, :, 10:13] (``rate_lead`` None:
    ``mpc_rate_map: predicted``), or with ``rate_lead`` (3,) the command that makes the world's rate loop reach
    them, ``omega_0 + rate_lead (omega_1 - omega_0)`` (``rate_loop_inverse``, :func:`rate_loop_lead`);
    ctbr and ctbr_loop: u = [T, wx, wy, wz] (ctbr_loop: the rate commands of its modelled rate loop):
    c = u_0[0] / m, rates = u_0[1:4]."""
    if kind == "rotor":
        thrust = u[0].sum(dim=-1, keepdim=True) / mass
        rates = x[1, :, 10:13]
        if rate_lead is not None:
            rates = x[0, :, 10:13] + rate_lead.to(x.dtype) * (rates - x[0, :, 10:13])
    else:
        thrust = u[0, :, :1] / mass
        rates = u[0, :, 1:4]
    return torch.cat([thrust, rates], dim=-1)


def mpc_mean(mpc, kind: str, mass: float, scale: ActionScale, C: torch.Tensor, c: torch.Tensor,
             x0_centred: torch.Tensor, u_init: torch.Tensor | None = None, rate_lead: torch.Tensor | None = None):
    """The AC-MPC actor's deterministic step after the cost map, shared by ``MPCActor`` and the flight runtime
    (``hil.export``): solve, map the solution to the action, normalize. Returns (mean (B, 4) in [-1, 1], sol)."""
    sol = mpc(x0_centred.to(C.dtype), C, c, u_init=u_init)
    mean = scale.to_normalized_t(mpc_action(kind, sol.u, sol.x, mass, rate_lead)).clamp(-1.0, 1.0)
    return mean, sol


class MLPActor(nn.Module):
    """``squash`` (see ``acmpc.distributions``): tanh -> loc = MLP output, mean = tanh(loc); clip -> mean =
    clip(loc); tanh_clip -> mean = clip(1.1 tanh(loc)); tanh_mean -> loc = mean = tanh(MLP output)."""

    def __init__(self, obs_dim: int, hidden: list[int], squash: str = "tanh"):
        super().__init__()
        self.net = mlp([obs_dim, *hidden, 4], out_gain=0.01)
        self.squash = squash

    def forward(self, obs: torch.Tensor, x0: torch.Tensor | None = None, u_init: torch.Tensor | None = None
                ) -> ActorOutput:
        y = self.net(obs)
        if self.squash == "tanh_mean":
            y = torch.tanh(y)
            return ActorOutput(mean=y, loc=y)
        return ActorOutput(mean=squash_action(self.squash, y), loc=y)


class MPCActor(nn.Module):
    """Cost map + differentiable MPC. ``x0`` is the world state [p, q, v, omega] (B, 13) (rotor) or (B, 10)."""

    def __init__(self, obs_dim: int, drone: DroneParams, scale: ActionScale, horizon: int = 2,
                 mpc_model: str = "rotor", cost: str = "diag", hidden: list[int] | None = None,
                 q_min: float = 0.1, q_max: float = 1e5, p_max: float = 100.0, max_iter: int = 5,
                 tol: float = 1e-3, squash: str = "tanh", dt: float = 0.02, u_tol: float = 1e-2,
                 rate_map: str = "predicted"):
        """``dt``: the MPC model's step (s) = the env's control period (``make_agent`` passes it). ``tol`` /
        ``u_tol``: the solver's convergence thresholds (absolute projected gradient / last Newton step in N or
        rad/s; :mod:`acmpc.solver`). ``rate_map``: how the rotor model's plan becomes the rate command
        (:func:`mpc_action`; ``rate_loop_inverse`` only for ``rotor``)."""
        super().__init__()
        if rate_map not in RATE_MAPS or (rate_map != "predicted" and mpc_model != "rotor"):
            raise ValueError(f"rate_map {rate_map!r} needs one of {RATE_MAPS} ('rate_loop_inverse': rotor model)")
        self.rate_map = rate_map
        self.rate_lead = None if rate_map == "predicted" else torch.as_tensor(rate_loop_lead(drone, dt))
        self.squash = squash
        from acmpc.dynamics import make_model
        from acmpc.solver import DiffMPC, MPCSettings

        self.model = make_model(mpc_model, drone, dt=dt, integrator="rk4")
        self.mpc = DiffMPC(self.model, horizon=horizon, settings=MPCSettings(max_iter=max_iter, tol=tol, u_tol=u_tol))
        self.kind, self.N, self.scale, self.mass = mpc_model, horizon, scale, drone.mass
        tau_ref = torch.cat([self.model.hover_state(1)[0], self.model.hover_u]).float()
        self.costmap = CostMap(obs_dim, self.model.nx + self.model.nu, horizon, cost, hidden, q_min, q_max, p_max,
                               tau_ref=tau_ref)

    def hover_u(self, batch: int) -> torch.Tensor:
        """(N, B, nu) hover input sequence: the warm start after a reset."""
        hu = torch.as_tensor(np.asarray(self.model.hover_u), dtype=torch.float32)
        return hu.expand(self.N, batch, -1).clone()

    def centred(self, x0: torch.Tensor) -> torch.Tensor:
        return centre_state(x0)

    def forward(self, obs: torch.Tensor, x0: torch.Tensor, u_init: torch.Tensor | None = None) -> ActorOutput:
        C, c = self.costmap(obs)
        mean, sol = mpc_mean(self.mpc, self.kind, self.mass, self.scale, C, c, self.centred(x0), u_init,
                             self.rate_lead)
        return ActorOutput(mean=mean, loc=loc_from_action(self.squash, mean), u=sol.u, x=sol.x, failed=sol.failed,
                           iters=sol.iters, converged=sol.converged, active=sol.active)


def state_size(actor: nn.Module) -> int:
    """Width of the world state x0 the actor takes: its MPC model's nx, or 13 ([p, q, v, omega]) for AC-MLP."""
    model = getattr(actor, "model", None)
    return int(model.nx) if model is not None else 13


class ActorCritic(nn.Module):
    def __init__(self, actor: nn.Module, obs_dim: int, hidden: list[int], log_std_init: float):
        super().__init__()
        self.actor = actor  # its ``squash`` decides the action distribution
        self.critic = mlp([obs_dim, *hidden, 1], out_gain=1.0)
        self.log_std = nn.Parameter(torch.full((4,), float(log_std_init)))

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.critic(obs).squeeze(-1)

    def dist(self, out: ActorOutput) -> ActionDistribution:
        loc = out.mean if out.loc is None else out.loc
        return ActionDistribution(self.actor.squash, loc, self.log_std)
