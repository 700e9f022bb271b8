"""The CAPS temporal smoothness term: pair bookkeeping by hand, the loss's numbers, and that one update with it
makes the deterministic policy's consecutive actions closer than the same update without it."""

import dataclasses

import numpy as np
import pytest
import torch

from acmpc.action_smoothness import next_step_index, temporal_loss
from acmpc.config import TrainConfig
from acmpc.ppo import Trainer
from quadrace import ConfigError


def test_next_step_index_by_hand():
    dones = np.array([[False, True, False],
                      [False, False, True],
                      [True, False, False]])  # (T=3, B=3)
    # sample t * 3 + b -> (t + 1) * 3 + b unless the episode ended at t or t is the last step
    assert next_step_index(dones).tolist() == [3, -1, 5, 6, 7, -1, -1, -1, -1]


def test_temporal_loss_numbers():
    m = torch.tensor([[0.0, 1.0], [1.0, 1.0]])
    n = torch.tensor([[1.0, 1.0], [1.0, -1.0]])
    assert float(temporal_loss(m, n)) == pytest.approx((1.0 + 4.0) / 2)
    empty = torch.zeros(0, 2, requires_grad=True)
    assert float(temporal_loss(empty, empty).detach()) == 0.0


def test_smooth_coef_is_validated():
    with pytest.raises(ConfigError, match="smooth_coef"):
        TrainConfig(smooth_coef=-1.0).validate()


def _pair_jitter(tr: Trainer, buf) -> float:
    """mean |mu(o_t) - mu(o_t+1)|^2 of the deterministic policy over the rollout's consecutive pairs."""
    T, B = buf.dones.shape
    nxt = next_step_index(buf.dones)
    i = np.flatnonzero(nxt >= 0)
    obs = torch.as_tensor(buf.obs.reshape(T * B, -1))
    x0 = torch.as_tensor(buf.x0.reshape(T * B, -1))
    u = torch.as_tensor(buf.u_init.transpose(1, 0, 2, 3).reshape(tr.cfg.horizon, T * B, -1)) if tr.is_mpc else None
    with torch.no_grad():
        mu = tr.agent.actor(obs, x0, u).mean
    return float(((mu[i] - mu[nxt[i]]) ** 2).sum(1).mean())


@pytest.mark.parametrize("agent", ["acmlp", "acmpc"])
def test_update_with_the_term_smooths_the_mean_action(tmp_path, agent):
    # lr 3e-3: one update must move the policy visibly (measured: MLP jitter x0.28, AC-MPC x0.60 with w = 50)
    cfg = TrainConfig(track="hover", agent=agent, drones=16, n_steps=32, minibatch_size=128, epochs=3, iterations=1,
                      hidden=[32, 32], checkpoint_every=100, seed=5, eval_episodes=0, lr=3e-3, lr_final=3e-3)
    tr = Trainer(cfg, tmp_path / "run", quiet=True)
    buf, _, _ = tr.rollout()
    agent0 = {k: v.clone() for k, v in tr.agent.state_dict().items()}
    opt0 = tr.opt.state_dict()
    jitter = {}
    for w in (0.0, 50.0):
        tr.agent.load_state_dict(agent0)
        tr.opt.load_state_dict(opt0)
        tr.cfg = dataclasses.replace(cfg, smooth_coef=w)
        torch.manual_seed(0)  # the same minibatches
        logs = tr.update(buf)
        assert ("smooth_loss" in logs) == (w > 0)
        jitter[w] = _pair_jitter(tr, buf)
    assert np.isfinite(list(jitter.values())).all()
    assert jitter[50.0] < 0.8 * jitter[0.0], jitter
