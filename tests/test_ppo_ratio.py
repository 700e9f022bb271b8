"""The PPO ratio of AC-MPC: the action mean the update recomputes equals the rollout's (same observation, state,
warm start, parameters, dtype), so before the first gradient step the ratio is 1 to round-off."""

import numpy as np
import torch
from tiny_configs import tiny_cfg

from acmpc.distributions import ActionDistribution
from acmpc.ppo import Trainer


class _Recorder:
    """Wraps the actor's forward; keeps (obs, x0, u_init, mean, loc) of every call."""

    def __init__(self, actor):
        self.actor, self.forward, self.calls = actor, actor.forward, []

    def __call__(self, obs, x0, u_init=None):
        out = self.forward(obs, x0, u_init)
        self.calls.append({"obs": obs.detach().clone(), "x0": x0.detach().clone(),
                           "u_init": None if u_init is None else u_init.detach().clone(),
                           "mean": out.mean.detach().clone(), "loc": out.loc.detach().clone(),
                           "converged": None if out.converged is None else out.converged.clone()})
        return out


def test_update_recomputes_the_rollout_action_mean(tmp_path):
    """Tiny AC-MPC hover run (N = 3, warm start on, float32). The rollout's per-step actor calls (B drones each)
    and the update's first minibatch (all T * B samples in one call, before any optimizer step) see the same
    inputs and give the same mean and distribution location, and the stored log-probabilities are those of the
    recomputed distribution. One solver iteration and a cost map scaled away from hover make the answer depend on
    the warm start (checked: without it the mean moves by > 1e-3), so a rollout/update mismatch shows."""
    cfg = tiny_cfg(agent="acmpc", horizon=3, drones=8, n_steps=12, minibatch_size=96, epochs=1, iterations=1,
                   hidden=[16, 16], seed=5, mpc_max_iter=1)
    tr = Trainer(cfg, tmp_path / "r", quiet=True)
    with torch.no_grad():
        tr.agent.actor.costmap.net[-1].weight.mul_(100.0)  # targets away from hover (initial output gain 0.01)
    rec = _Recorder(tr.agent.actor)
    tr.agent.actor.forward = rec
    # warm up a few steps so the warm starts are not all hover
    tr.rollout()
    rec.calls.clear()
    buf, _, _ = tr.rollout()
    roll = rec.calls[: cfg.n_steps]
    assert len(roll) == cfg.n_steps
    warm = torch.stack([c["u_init"] for c in roll])  # (T, N, B, nu)
    hover = tr.agent.actor.hover_u(cfg.drones)
    assert not torch.equal(warm, hover.expand_as(warm))  # the warm start really is in play
    n = cfg.n_steps * cfg.drones
    rec.calls.clear()
    perm = torch.randperm(n, generator=torch.Generator().manual_seed(0))
    log_std = tr.agent.log_std.detach().clone()  # the rollout's (the update changes it)
    with torch.no_grad():  # the same samples and parameters without the warm start (not recorded)
        cold = rec.forward(torch.cat([c["obs"] for c in roll])[perm], torch.cat([c["x0"] for c in roll])[perm])
    tr.update(buf, schedule=[[perm]])
    upd = rec.calls[0]

    def flat(key):  # rollout calls (T of them, B rows each) in the update's flat order t * B + b
        return torch.cat([c[key] for c in roll])[perm]

    assert torch.equal(upd["obs"], flat("obs")) and torch.equal(upd["x0"], flat("x0"))
    roll_u = torch.cat([c["u_init"] for c in roll], dim=1)[:, perm]  # (N, T * B, nu)
    assert upd["u_init"].dtype == roll_u.dtype and torch.equal(upd["u_init"], roll_u)
    assert upd["mean"].dtype == flat("mean").dtype == torch.float32
    err = float((upd["mean"] - flat("mean")).abs().max())
    assert err <= 1e-5, err
    assert float((upd["loc"] - flat("loc")).abs().max()) <= 1e-4
    # the ratio at the first minibatch: log-probabilities of the stored pre-squash samples
    dist = ActionDistribution(tr.agent.actor.squash, upd["loc"], log_std)
    logp_new = dist.log_prob(torch.as_tensor(buf.actions.reshape(n, 4))[perm])
    logp_old = torch.as_tensor(buf.logp.reshape(n))[perm]
    assert float((logp_new - logp_old).abs().max()) <= 1e-4
    assert np.isfinite(buf.logp).all()
    assert float((cold.mean - upd["mean"]).abs().max()) > 1e-3  # a missing warm start would fail the check
