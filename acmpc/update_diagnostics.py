"""What one PPO update did, beyond its mean losses: the quantities that move when an update blows up.

Row keys (one value per iteration, written to ``metrics.jsonl`` and TensorBoard by ``acmpc.train_log``), over the
minibatch steps the update took:

- ``kl_max``: the largest minibatch approx KL ((r - 1) - log r, nats; ``kl`` is their mean).
- ``ratio_min``, ``ratio_max``: extremes of the probability ratio r = pi_new(z) / pi_old(z) over every sample.
- ``grad_norm``, ``grad_norm_max``: 2-norm of the whole gradient before clipping (mean, max over steps);
  ``grad_norm_actor(_max)``: the actor's part (AC-MPC: the cost map's network, the MPC has no parameters;
  AC-MLP: the MLP), ``grad_norm_critic(_max)``: the critic's. Loss units per parameter unit.
- ``action_mean_saturated``: share of the recomputed action means (samples x 4 axes) at the squash's edge,
  |mean| >= ``acmpc.distributions.LOC_EDGE`` (tanh: loc = atanh(mean) is steepest there, d loc / d mean up to
  1 / (1 - LOC_EDGE^2) = 500, so a small move of the mean moves loc by many sigma).
- AC-MPC only: ``update_mpc_nonconvergence`` (share of the update's solves that are finite but missed the
  convergence test), ``update_mpc_active_u0`` (share of first-stage MPC inputs u_0, over samples x nu, held at a
  bound), ``costmap_z_min``, ``costmap_z_max`` (range of the cost map's raw outputs z, before the sigmoids that
  bound q and p; ``acmpc.costmap``), ``costmap_z_saturated`` (share of |z| > ``Z_SATURATED``: the sigmoid is
  within 0.7 % of its limit there, so q / p sit at q_min / q_max / +-p_max and their gradient is ~0).

The rollout's own counterparts are ``mpc_nonconvergence_rate`` and ``mpc_active_u0`` (``acmpc.ppo``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import torch

from acmpc import distributed
from acmpc.distributed import DistContext
from acmpc.distributions import LOC_EDGE

Z_SATURATED = 5.0  # |z| above which sigmoid(z) is within 0.7 % of 0 or 1


def grad_norm(params: Iterable[torch.nn.Parameter]) -> float:
    """2-norm of the gradients of ``params`` (those without one count as 0)."""
    sq = [p.grad.detach().double().pow(2).sum() for p in params if p.grad is not None]
    return math.sqrt(float(torch.stack(sq).sum())) if sq else 0.0


class UpdateDiagnostics:
    """``diag = UpdateDiagnostics(actor)``; per minibatch step ``diag.step(log_ratio, kl, out)`` and
    ``diag.gradients(total, actor_norm, critic_norm)``; ``diag.summary(ctx)`` -> the row keys above;
    ``diag.close()`` removes the cost-map hook (call it in a ``finally``)."""

    def __init__(self, actor: torch.nn.Module):
        self.ratio_min, self.ratio_max = math.inf, -math.inf
        self.kl: list[float] = []
        self.grads: dict[str, list[float]] = {"grad_norm": [], "grad_norm_actor": [], "grad_norm_critic": []}
        self.solves = self.unconverged = self.u0 = self.u0_active = self.means = self.means_edge = 0
        self.z_min, self.z_max, self.z_n, self.z_sat = math.inf, -math.inf, 0, 0
        costmap = getattr(actor, "costmap", None)
        self._hook = None if costmap is None else costmap.net.register_forward_hook(self._costmap_output)

    def _costmap_output(self, module, inputs, z: torch.Tensor) -> None:
        z = z.detach()
        if z.numel():
            self.z_min, self.z_max = min(self.z_min, float(z.min())), max(self.z_max, float(z.max()))
            self.z_n += z.numel()
            self.z_sat += int((z.abs() > Z_SATURATED).sum())

    def step(self, log_ratio: torch.Tensor, kl: float, out) -> None:
        """One minibatch that took a gradient step: log r (M,), its approx KL, the actor's output."""
        r = log_ratio.detach().exp()
        self.ratio_min, self.ratio_max = min(self.ratio_min, float(r.min())), max(self.ratio_max, float(r.max()))
        self.kl.append(float(kl))
        self.means += int(out.mean.numel())
        self.means_edge += int((out.mean.detach().abs() >= LOC_EDGE).sum())
        if out.converged is not None:
            self.solves += int(out.converged.numel())
            self.unconverged += int((~out.converged & ~out.failed).sum())
            self.u0 += int(out.active[0].numel())
            self.u0_active += int(out.active[0].sum())

    def gradients(self, total: float, actor: float, critic: float) -> None:
        for k, v in (("grad_norm", total), ("grad_norm_actor", actor), ("grad_norm_critic", critic)):
            self.grads[k].append(float(v))

    def summary(self, ctx: DistContext) -> dict[str, float]:
        """The row keys; extremes over all ranks, shares of all ranks' solves (gradients are already averaged
        over the ranks, so their norms agree)."""
        if not self.kl:
            return {}
        nan = float("nan")
        hi = distributed.global_max([max(self.kl), self.ratio_max, -self.ratio_min, self.z_max, -self.z_min,
                                     *(max(v) for v in self.grads.values())], ctx)
        counts = distributed.global_sums([self.solves, self.unconverged, self.u0, self.u0_active, self.z_n,
                                          self.z_sat, self.means, self.means_edge], ctx)
        out = {"kl_max": float(hi[0]), "ratio_max": float(hi[1]), "ratio_min": float(-hi[2])}
        for i, (k, v) in enumerate(self.grads.items()):
            out[k] = float(sum(v) / len(v))
            out[k + "_max"] = float(hi[5 + i])
        solves, unconverged, u0, u0_active, z_n, z_sat, means, means_edge = counts
        out["action_mean_saturated"] = float(means_edge / means) if means else nan
        if solves:
            out["update_mpc_nonconvergence"] = float(unconverged / solves)
            out["update_mpc_active_u0"] = float(u0_active / u0) if u0 else nan
        if z_n:
            out |= {"costmap_z_min": float(-hi[4]), "costmap_z_max": float(hi[3]),
                    "costmap_z_saturated": float(z_sat / z_n)}
        return out

    def close(self) -> None:
        if self._hook is not None:
            self._hook.remove()
            self._hook = None
