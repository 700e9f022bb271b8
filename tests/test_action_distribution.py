"""The action distribution (acmpc/distributions.py): log-probs of what the world receives, entropy, actors,
the rollout's stored samples, the entropy-collapse warning, multi-seed runs."""

import functools
import json
import math

import numpy as np
import pytest
import torch
from tiny_configs import tiny_cfg
from torch.distributions import Normal, TransformedDistribution
from torch.distributions.transforms import AffineTransform, TanhTransform

from acmpc.config import TrainConfig
from acmpc.distributions import (
    HEADROOM,
    SQUASHES,
    ActionDistribution,
    gaussian_entropy_per_axis,
    loc_from_action,
    squash_action,
)
from acmpc.policy import ActionScale, MLPActor
from acmpc.ppo import Trainer

LOG_STD = torch.tensor([-0.5, 0.0, -1.2, 0.3], dtype=torch.float64)


def _dist(squash, loc):
    return ActionDistribution(squash, loc, LOG_STD)


def test_tanh_log_prob_is_the_density_of_the_world_action():
    """Against torch's own TransformedDistribution(Normal, Tanh) evaluated at the action the world receives."""
    g = torch.Generator().manual_seed(0)
    loc = torch.randn(256, 4, generator=g, dtype=torch.float64) * 2.0
    d = _dist("tanh", loc)
    z = d.sample()
    a = d.to_world(z)
    ref = TransformedDistribution(Normal(loc, LOG_STD.exp()), [TanhTransform()])
    keep = a.abs().max(-1).values < 1 - 1e-6  # TanhTransform's inverse is inexact at |a| -> 1
    np.testing.assert_allclose(d.world_log_prob(z)[keep], ref.log_prob(a).sum(-1)[keep], rtol=1e-6, atol=1e-6)


def test_tanh_world_density_matches_a_histogram_of_samples():
    """1-D: the histogram of tanh(z) samples matches exp(world_log_prob) integrated over each bin."""
    torch.manual_seed(1)
    d = ActionDistribution("tanh", torch.full((400_000, 1), 0.8, dtype=torch.float64),
                           torch.tensor([-0.3], dtype=torch.float64))
    a = d.to_world(d.sample())[:, 0].numpy()
    edges = np.linspace(-0.99, 0.99, 23)
    hist, _ = np.histogram(a, bins=edges)
    fine = torch.linspace(-0.99, 0.99, 22 * 200 + 1, dtype=torch.float64)
    z = torch.atanh(fine)[:, None]
    dens = ActionDistribution("tanh", torch.full_like(z, 0.8), torch.tensor([-0.3], dtype=torch.float64)
                              ).world_log_prob(z).exp().numpy()
    mass = np.add.reduceat(dens[:-1] * np.diff(fine.numpy()), np.arange(0, 22 * 200, 200))
    np.testing.assert_allclose(hist / a.size, mass, atol=2.5e-3)


def test_clip_world_action_and_log_prob():
    loc = torch.tensor([[2.0, -3.0, 0.1, 0.0]], dtype=torch.float64)
    d = _dist("clip", loc)
    z = torch.tensor([[1.5, -0.5, 0.2, -2.0]], dtype=torch.float64)
    np.testing.assert_allclose(d.to_world(z), [[1.0, -0.5, 0.2, -1.0]])
    ref = Normal(loc, LOG_STD.exp()).log_prob(z).sum(-1)
    np.testing.assert_allclose(d.log_prob(z), ref)
    np.testing.assert_allclose(d.world_log_prob(z), ref)  # no Jacobian: the clip is the world's


@pytest.mark.parametrize("squash", SQUASHES)
def test_entropy_closed_form_and_monte_carlo(squash):
    torch.manual_seed(2)
    d = _dist(squash, torch.zeros(200_000, 4, dtype=torch.float64))
    closed = (0.5 * math.log(2 * math.pi * math.e) + LOG_STD).sum()
    np.testing.assert_allclose(d.entropy()[0], closed, rtol=1e-12)
    np.testing.assert_allclose(gaussian_entropy_per_axis(LOG_STD).sum(), closed, rtol=1e-12)
    mc = -d.log_prob(d.sample()).mean()
    assert abs(float(mc) - float(closed)) < 0.02


def test_mlp_actor_deterministic_action_is_the_squashed_location():
    torch.manual_seed(0)
    obs = torch.randn(32, 10) * 50.0
    for squash in SQUASHES:
        actor = MLPActor(10, [8], squash=squash)
        with torch.no_grad():
            actor.net[-1].weight.mul_(1000.0)  # push the outputs past the bounds
        out = actor(obs)
        assert out.mean.abs().max() <= 1.0
        if squash == "tanh":
            np.testing.assert_allclose(out.mean.detach(), torch.tanh(out.loc).detach(), rtol=1e-6)
            assert out.loc.abs().max() > 1.5  # unbounded location: full thrust does not need a small sigma
        elif squash == "clip":
            np.testing.assert_allclose(out.mean.detach(), out.loc.clamp(-1, 1).detach())
        elif squash == "tanh_clip":
            np.testing.assert_allclose(out.mean.detach(), (HEADROOM * torch.tanh(out.loc)).clamp(-1, 1).detach())
        else:
            assert out.loc.abs().max() <= 1.0


def test_mpc_location_round_trips_to_the_mpc_action():
    a = torch.tensor([[-1.0, -0.5, 0.0, 0.999], [1.0, 0.3, -0.999, 0.5]])
    loc = loc_from_action("tanh", a)
    assert torch.isfinite(loc).all()
    np.testing.assert_allclose(torch.tanh(loc), a, atol=1e-3)
    assert torch.equal(loc_from_action("clip", a), a)
    loc = loc_from_action("tanh_clip", a)  # every action, the bounds included, is a finite location
    assert torch.isfinite(loc).all()
    np.testing.assert_allclose(squash_action("tanh_clip", loc), a, atol=1e-6)


def test_tanh_clip_log_prob_is_the_density_of_interior_world_actions():
    g = torch.Generator().manual_seed(1)
    loc = torch.randn(256, 4, generator=g, dtype=torch.float64)
    d = _dist("tanh_clip", loc)
    z = d.sample()
    a = d.to_world(z)
    ref = TransformedDistribution(Normal(loc, LOG_STD.exp()), [TanhTransform(), AffineTransform(0.0, HEADROOM)])
    keep = a.abs().max(-1).values < 1 - 1e-6  # the clipped samples are point masses at the bounds
    assert keep.sum() > 50
    np.testing.assert_allclose(d.world_log_prob(z)[keep], ref.log_prob(a).sum(-1)[keep], rtol=1e-6, atol=1e-6)


def test_action_scale_round_trip():
    scale = ActionScale(np.array([0.0, -10, -10, -5]), np.array([40.0, 10, 10, 5]), np.array([9.81, 0, 0, 0]))
    a = np.random.default_rng(0).uniform(-1, 1, (100, 4))
    back = scale.to_normalized_t(torch.as_tensor(scale.to_physical(a)))
    np.testing.assert_allclose(back.numpy(), a, atol=1e-12)
    np.testing.assert_allclose(scale.to_physical(np.zeros((1, 4)))[0], scale.centre)


tiny_cfg = functools.partial(tiny_cfg, iterations=2, eval_episodes=4)


@pytest.mark.parametrize("agent", ["acmlp", "acmpc"])
def test_rollout_stores_presquash_samples_and_their_log_probs(tmp_path, agent):
    tr = Trainer(tiny_cfg(agent=agent, init_log_std=0.5), tmp_path / agent, quiet=True)
    buf, _, _ = tr.rollout()
    assert np.abs(buf.actions).max() > 1.0  # z, not the squashed action
    out = tr.agent.actor(torch.as_tensor(buf.obs[0]), torch.as_tensor(buf.x0[0]),
                         tr.agent.actor.hover_u(tr.cfg.drones) if agent == "acmpc" else None)
    d = tr.agent.dist(out)
    np.testing.assert_allclose(d.log_prob(torch.as_tensor(buf.actions[0])).detach(), buf.logp[0], rtol=1e-4,
                               atol=1e-4)


def test_checkpoint_without_squash_field_loads_as_the_previous_distribution():
    cfg = TrainConfig.from_checkpoint({"track": "hover", "agent": "acmlp"}, source="old.pt")
    assert cfg.squash == "tanh_mean"
    assert TrainConfig.from_checkpoint({"squash": "clip"}, source="x").squash == "clip"
    assert TrainConfig.from_checkpoint({"squash": "tanh", "agent": "acmpc"}, source="x").action_squash == "tanh"


def test_default_distribution_per_agent_is_stored_resolved(tmp_path):
    """Unset squash: tanh_clip for AC-MPC, tanh for AC-MLP; the checkpoint's
    config names the one used, so a later change of default cannot change what a run resumes with."""
    assert TrainConfig().squash is None
    assert TrainConfig(agent="acmpc").action_squash == "tanh_clip"
    assert TrainConfig(agent="acmlp").action_squash == "tanh"
    assert TrainConfig(agent="acmpc", squash="tanh").action_squash == "tanh"
    for agent, squash in (("acmpc", "tanh_clip"), ("acmlp", "tanh")):
        tr = Trainer(tiny_cfg(agent=agent), tmp_path / agent, quiet=True)
        assert tr.cfg.squash == squash and tr.agent.actor.squash == squash


def test_mpc_action_onto_its_bound_moves_the_clip_distribution_little_and_the_tanh_one_far():
    """The measured AC-MPC blow-up (docs/training.md): within one update an MPC input moved from 0.85 onto its
    bound 1.0, ~0.5 sigma in the action space. The PPO log-ratio of the rollout's samples then stays small for
    the clip distribution (location = the action) and explodes for tanh (location = atanh of the action)."""
    log_std = torch.full((4,), -1.2)  # the AC-MPC default: sigma 0.30
    old = torch.tensor([[0.15, 0.1, 0.85, -0.03]]).expand(20000, 4)
    new = torch.tensor([[0.15, 0.1, 1.0, -0.03]]).expand(20000, 4)
    kl = {}
    for squash in ("clip", "tanh_clip", "tanh"):
        d_old = ActionDistribution(squash, loc_from_action(squash, old), log_std)
        d_new = ActionDistribution(squash, loc_from_action(squash, new), log_std)
        torch.manual_seed(0)
        z = d_old.sample()
        log_ratio = d_new.log_prob(z) - d_old.log_prob(z)
        kl[squash] = float(((log_ratio.exp() - 1) - log_ratio).mean())  # PPO's approx KL
    assert kl["clip"] < 0.2
    assert kl["tanh"] > 100 * kl["clip"]
    assert kl["tanh_clip"] < kl["tanh"] / 10


def test_entropy_collapse_warning(tmp_path):
    tr = Trainer(tiny_cfg(iterations=1), tmp_path / "collapse", quiet=True)
    with torch.no_grad():
        tr.agent.log_std.fill_(tr.cfg.log_std_init - 2.0)
    with pytest.warns(RuntimeWarning, match="exploration collapsed"):
        rows = tr.train(progress=False)
    assert rows[-1]["entropy_collapse"] == 1.0
    for k in ("std_c", "std_wx", "std_wy", "std_wz", "entropy", "kl", "clipfrac", "explained_variance", "lr",
              "gates_passed", "best_lap_time"):
        assert k in rows[-1]


@pytest.mark.parametrize("std, success, gates, collapsed", [
    (0.15, 0.0, 0.2, True),            # no MPVE, lambda 0.5, seed 2 at 4 M: std halved, 0.2 gates: a real collapse
    (0.15, 0.0, float("nan"), True),   # no episode ended this iteration: nothing learned either
    (0.15, 0.0, 3.5, False),           # learning the track, no lap yet (log-std 0.0 seeds that went on to fly)
    (0.15, 0.02, 0.5, False),          # some laps
    (0.31, 0.0, 0.0, False),           # std not yet below half its initial 0.6
])
def test_exploration_collapse_needs_low_std_and_nothing_learned(std, success, gates, collapsed):
    from acmpc.ppo import exploration_collapsed

    assert exploration_collapsed(std, 0.6, success, gates) is collapsed


def test_seeds_spread_and_reuse(tmp_path):
    from acmpc.seeds import train_seeds

    out = tmp_path / "seeds"
    res = train_seeds(tiny_cfg(iterations=1), [0, 1], out, progress=False)
    assert res["seeds"] == [0, 1] and len(res["rows"]) == 2
    assert (out / "s0" / "eval.json").exists() and (out / "seeds.md").read_text().count("\n| ") >= 2
    spread = json.loads((out / "seeds.json").read_text())["spread"]["eval_success_rate"]
    assert spread["n"] == 2 and spread["min"] <= spread["mean"] <= spread["max"]
    stamp = (out / "s1" / "eval.json").stat().st_mtime_ns
    train_seeds(tiny_cfg(iterations=1), [0, 1], out, progress=False)  # finished seeds are reused
    assert (out / "s1" / "eval.json").stat().st_mtime_ns == stamp
    import shutil

    moved = tmp_path / "moved"  # a finished study copied elsewhere names the folders it is in now
    shutil.copytree(out, moved)
    again = train_seeds(tiny_cfg(iterations=1), [0, 1], moved, progress=False)
    assert [r["run"] for r in again["rows"]] == [str(moved / "s0"), str(moved / "s1")]
    from quadrace import ConfigError

    with pytest.raises(ConfigError, match="hidden"):
        train_seeds(tiny_cfg(iterations=1, hidden=[8]), [0], out, progress=False)
