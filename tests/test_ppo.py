"""PPO pieces against hand computations; cost maps; MPVE targets; checkpoints; resume; a tiny learning run."""

import math
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch
from tiny_configs import tiny_cfg

from acmpc.checkpoint import load_checkpoint, save_checkpoint
from acmpc.config import TrainConfig
from acmpc.costmap import CostMap
from acmpc.mpve import mpve_targets
from acmpc.ppo import Trainer, compute_gae, ppo_policy_loss, value_loss
from quadrace import ConfigError


def test_gae_hand_computed():
    # T = 3, B = 1, gamma = 0.5, lambda = 0.5, episode ends after step 1
    r = np.array([[1.0], [2.0], [3.0]])
    v = np.array([[0.5], [1.0], [2.0]])
    d = np.array([[0.0], [1.0], [0.0]])
    last = np.array([4.0])
    adv, ret = compute_gae(r, v, d, last, gamma=0.5, lam=0.5)
    d2 = 3.0 + 0.5 * 4.0 - 2.0  # 3.0
    d1 = 2.0 - 1.0  # terminal: no bootstrap -> 1.0
    d0 = 1.0 + 0.5 * 1.0 - 0.5  # 1.0
    a1 = d1
    a0 = d0 + 0.25 * a1
    np.testing.assert_allclose(adv[:, 0], [a0, a1, d2])
    np.testing.assert_allclose(ret, adv + v)


def test_gae_lambda_one_is_discounted_return():
    r = np.array([[1.0], [1.0], [1.0]])
    v = np.zeros((3, 1))
    adv, _ = compute_gae(r, v, np.zeros((3, 1)), np.array([0.0]), gamma=0.9, lam=1.0)
    np.testing.assert_allclose(adv[0, 0], 1 + 0.9 + 0.81)


def test_ppo_clip_objective_known_numbers():
    logp_old = torch.zeros(4)
    ratios = torch.tensor([0.5, 1.0, 1.1, 1.5])
    adv = torch.tensor([1.0, -1.0, 2.0, 1.0])
    loss, kl, clipfrac = ppo_policy_loss(ratios.log(), logp_old, adv, clip=0.2)
    # per sample: max(-A r, -A clip(r)) = [-0.5, 1.0, -2.2, -1.2] -> mean -0.725
    assert float(loss) == pytest.approx(-0.725)
    assert float(clipfrac) == pytest.approx(0.5)
    expected_kl = np.mean([(r - 1) - math.log(r) for r in [0.5, 1.0, 1.1, 1.5]])
    assert float(kl) == pytest.approx(expected_kl, rel=1e-5)


def test_value_loss_known_numbers():
    assert float(value_loss(torch.tensor([1.0, 2.0]), torch.tensor([0.0, 4.0]))) == pytest.approx(0.5 * 2.5)


@pytest.mark.parametrize("kind", ["diag", "cholesky", "full"])
def test_cost_maps_shapes_bounds_and_definiteness(kind):
    torch.manual_seed(0)
    n, N, B = 17, 3, 5
    cm = CostMap(obs_dim=6, n_tau=n, horizon=N, kind=kind, hidden=[16], q_min=0.1, q_max=1e5, p_max=50.0)
    with torch.no_grad():  # push the outputs to extremes too
        cm.net[-1].weight.mul_(1e3)
    C, c = cm(torch.randn(B, 6) * 10)
    assert c.shape == (N, B, n) and torch.all(c.abs() <= 50.0)  # tau_ref = 0: c = p is bounded
    ref = torch.linspace(-1, 1, n)
    cm_ref = CostMap(obs_dim=6, n_tau=n, horizon=N, kind=kind, hidden=[16], tau_ref=ref)
    cm_ref.load_state_dict(cm.state_dict())
    C2, c2 = cm_ref(torch.zeros(B, 6))
    Cd = torch.diag_embed(C2) if kind == "diag" else C2
    p = c2 + (Cd @ ref)  # the bounded part: c = p - C tau_ref
    assert torch.all(p.abs() <= cm.p_max)
    if kind == "diag":
        assert C.shape == (N, B, n)
        assert torch.all(C >= 0.1 * (1 - 1e-5)) and torch.all(C <= 1e5 * (1 + 1e-5))
    else:
        assert C.shape == (N, B, n, n)
        torch.testing.assert_close(C, C.transpose(-1, -2))
        eig = torch.linalg.eigvalsh(C.double())
        assert torch.all(eig > 0)  # positive definite
        diag = torch.diagonal(C, dim1=-2, dim2=-1)
        assert torch.all(diag >= 0.1 * (1 - 1e-4))


def test_mpve_targets_hand_computed():
    r = torch.tensor([[1.0], [2.0], [3.0]])  # H = 3
    y = mpve_targets(r, torch.tensor([10.0]), gamma=0.5)
    np.testing.assert_allclose(y[:, 0].numpy(), [1 + 0.5 * 2 + 0.25 * 3 + 0.125 * 10, 2 + 0.5 * 3 + 0.25 * 10,
                                                 3 + 0.5 * 10])


def test_save_resume_equals_uninterrupted(tmp_path):
    full = Trainer(tiny_cfg(iterations=4), tmp_path / "full", quiet=True)
    full.train(progress=False)
    part = Trainer(tiny_cfg(iterations=4), tmp_path / "part", quiet=True)
    part.train(progress=False, stop_after=2)  # "killed" after iteration 2 (checkpoint_every=1)
    with open(tmp_path / "part" / "metrics.jsonl", "a") as f:  # rows logged after the last checkpoint + a cut line
        f.write('{"iteration": 3, "samples": 0}\n{"iteration": 4, "sam')
    del part
    resumed = Trainer(tiny_cfg(iterations=4), tmp_path / "part", resume=True, quiet=True)
    assert resumed.iteration == 2
    resumed.train(progress=False)
    for (k, a), b in zip(full.agent.state_dict().items(), resumed.agent.state_dict().values(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6, msg=k)
    assert full.history[-1]["reward_mean"] == pytest.approx(resumed.history[-1]["reward_mean"], rel=1e-5)
    import json

    logged = [json.loads(line)["iteration"] for line in (tmp_path / "part" / "metrics.jsonl").read_text().splitlines()]
    assert logged == [1, 2, 3, 4]


def test_resume_rejects_missing_and_mismatched(tmp_path):
    with pytest.raises(ConfigError, match="no checkpoint"):
        Trainer(tiny_cfg(), tmp_path / "nothing", resume=True, quiet=True)
    tr = Trainer(tiny_cfg(iterations=1), tmp_path / "r", quiet=True)
    tr.train(progress=False)
    ck = load_checkpoint(tmp_path / "r")
    ck["track"] = "circle"
    save_checkpoint(tmp_path / "r" / "checkpoint.pt", {k: v for k, v in ck.items() if k != "schema"})
    with pytest.raises(ConfigError, match="checkpoint is for track 'circle'"):
        Trainer(tiny_cfg(), tmp_path / "r", resume=True, quiet=True)
    (tmp_path / "r" / "checkpoint.pt").write_bytes(b"garbage")
    with pytest.raises(ConfigError, match="corrupt"):
        Trainer(tiny_cfg(), tmp_path / "r", resume=True, quiet=True)


def test_kill_during_checkpoint_write_leaves_loadable_checkpoint(tmp_path):
    save_checkpoint(tmp_path / "checkpoint.pt", {"config": {"a": 1}, "weights": torch.zeros(3)})
    script = textwrap.dedent(f"""
        import os, torch
        import acmpc.checkpoint as c
        real = c.os.replace
        def die(*a, **k):
            os._exit(9)  # killed after the temp file is written, before the rename
        c.os.replace = die
        c.save_checkpoint({str(tmp_path / 'checkpoint.pt')!r}, {{"config": {{"a": 2}}, "weights": torch.ones(10**6)}})
    """)
    env = dict(os.environ, PYTHONPATH=os.getcwd())
    proc = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True)
    assert proc.returncode == 9
    ck = load_checkpoint(tmp_path / "checkpoint.pt")
    assert ck["config"] == {"a": 1}


def test_nan_loss_stops_with_clear_message(tmp_path):
    from acmpc.ppo import TrainingDiverged

    tr = Trainer(tiny_cfg(iterations=2), tmp_path / "nan", quiet=True)
    tr.train(progress=False)  # leaves a good checkpoint
    with torch.no_grad():
        tr.agent.log_std.fill_(float("nan"))
    tr.cfg.iterations = 3
    with pytest.raises(TrainingDiverged, match="last good checkpoint"):
        tr.train(progress=False)
    assert load_checkpoint(tmp_path / "nan")["iteration"] == 2


def test_bad_config_values():
    for kw, needle in [({"agent": "dqn"}, "agent"), ({"cost": "tri"}, "cost"), ({"mpc_model": "x"}, "mpc_model"),
                       ({"horizon": 1}, "horizon")]:
        with pytest.raises(ConfigError, match=needle):
            TrainConfig(**kw).validate()


def test_tiny_hover_training_improves_return(tmp_path):
    """AC-MPC on hover: the deterministic policy's return on fixed starts improves after a short training."""
    from acmpc.evaluate import evaluate_agent

    # 48 iterations: at 24 the gain was seed luck (2026-12-17, seeds 0/1/2: +6.5/-0.9/-0.9 on the old solver);
    # at 48 both solvers gained +11..+49 on all three seeds
    cfg = tiny_cfg(agent="acmpc", drones=64, n_steps=50, minibatch_size=800, epochs=4, iterations=48,
                   hidden=[64, 64], seed=0, checkpoint_every=100)
    tr = Trainer(cfg, tmp_path / "learn", quiet=True)
    before, *_ = evaluate_agent(tr.cfg, tr.agent, tr.norm, episodes=32, seed=7)
    tr.train(progress=False)
    after, *_ = evaluate_agent(tr.cfg, tr.agent, tr.norm, episodes=32, seed=7)
    assert after["return_mean"] > before["return_mean"] + 10.0, (before["return_mean"], after["return_mean"])


def test_diverging_before_the_first_checkpoint_says_there_is_none(tmp_path):
    from acmpc.ppo import TrainingDiverged

    tr = Trainer(tiny_cfg(iterations=2), tmp_path / "early", quiet=True)
    with torch.no_grad():
        tr.agent.log_std.fill_(float("nan"))
    with pytest.raises(TrainingDiverged, match="No checkpoint was written yet"):
        tr.train(progress=False)


def test_resume_honours_allowed_changes_and_refuses_the_rest(tmp_path):
    import dataclasses

    run = tmp_path / "r"
    Trainer(tiny_cfg(iterations=2), run, quiet=True).train(progress=False)
    (run / ".checkpoint.pt.abc.tmp").write_bytes(b"x" * 10)  # an interrupted write's leftover
    tr = Trainer(tiny_cfg(), run, resume=True, quiet=True, changes={"iterations": 3, "threads": 1,
                                                                     "eval_episodes": 0})
    assert tr.cfg.iterations == 3 and tr.cfg.eval_episodes == 0 and tr.iteration == 2
    assert not (run / ".checkpoint.pt.abc.tmp").exists()
    with pytest.raises(ConfigError, match=r"cannot change drones \(8 -> 16\)"):
        Trainer(tiny_cfg(), run, resume=True, quiet=True, changes={"drones": 16})
    with pytest.raises(ConfigError, match="completed 2 iterations"):
        Trainer(tiny_cfg(), run, resume=True, quiet=True, changes={"iterations": 1})
    # a folder with logs but no checkpoint is not silently appended to
    (tmp_path / "half").mkdir()
    (tmp_path / "half" / "metrics.jsonl").write_text("{}\n")
    with pytest.raises(ConfigError, match="logs of another run but no checkpoint"):
        Trainer(dataclasses.replace(tiny_cfg()), tmp_path / "half", quiet=True)


def test_training_logs_mpc_failures_and_nonconvergence_separately(tmp_path):
    """mpc_nonconvergence_rate counts finite answers that missed the convergence test (1 iteration allowed here:
    most do), mpc_failure_rate the failed solves (none on this problem)."""
    tr = Trainer(tiny_cfg(agent="acmpc", iterations=1, mpc_max_iter=1, mpc_tol=1e-12), tmp_path / "r", quiet=True)
    row = tr.train(progress=False)[-1]
    assert row["mpc_failure_rate"] == 0.0
    assert 0.5 < row["mpc_nonconvergence_rate"] <= 1.0


@pytest.mark.parametrize("agent", ["acmlp", "acmpc"])
def test_target_kl_stops_the_epochs_and_off_changes_nothing(tmp_path, agent):
    """target_kl (CleanRL / SB3): an epoch whose mean approximate KL exceeds it ends the iteration's update; unset,
    every epoch runs and the networks equal a run with a target no epoch reaches."""
    import json

    def run(name, target):
        t = Trainer(tiny_cfg(agent=agent, epochs=4, iterations=2, target_kl=target), tmp_path / name, quiet=True)
        t.train(progress=False)
        rows = [json.loads(line) for line in (tmp_path / name / "metrics.jsonl").read_text().splitlines()]
        return t, rows

    off, rows_off = run("off", None)
    tight, rows_tight = run("tight", 1e-12)
    loose, rows_loose = run("loose", 1e3)  # the largest target_kl allowed; no epoch reaches it
    assert [r["epochs_run"] for r in rows_off] == [4, 4] == [r["epochs_run"] for r in rows_loose]
    assert [r["epochs_run"] for r in rows_tight] == [1, 1]  # the first epoch already moves the policy
    for a, b in zip(off.agent.parameters(), loose.agent.parameters(), strict=True):
        assert torch.equal(a, b)
    assert any(not torch.equal(a, b) for a, b in zip(off.agent.parameters(), tight.agent.parameters(), strict=True))
    with pytest.raises(ConfigError, match="target_kl"):
        tiny_cfg(target_kl=-1.0).validate()


@pytest.mark.parametrize("agent", ["acmlp", "acmpc"])
def test_minibatch_kl_stop_ends_the_update_mid_epoch(tmp_path, agent):
    """kl_stop 'minibatch' (SB3): the KL is checked before every gradient step after the first, so a target the
    first step already exceeds stops the update after one step (1 of 2 minibatches: half an epoch) and logs the KL it
    stopped at; a target no step reaches runs every epoch and equals the run without a target, bit for bit."""
    import json

    def run(name, target):
        t = Trainer(tiny_cfg(agent=agent, epochs=3, iterations=2, target_kl=target, kl_stop="minibatch"),
                    tmp_path / name, quiet=True)
        t.train(progress=False)
        return t, [json.loads(line) for line in (tmp_path / name / "metrics.jsonl").read_text().splitlines()]

    off = Trainer(tiny_cfg(agent=agent, epochs=3, iterations=2), tmp_path / "off", quiet=True)
    off.train(progress=False)
    loose, rows_loose = run("loose", 1e3)  # the largest target_kl allowed; no epoch reaches it
    tight, rows_tight = run("tight", 1e-12)
    assert [r["epochs_run"] for r in rows_loose] == [3, 3]
    assert all("kl_at_stop" not in r for r in rows_loose)
    assert [r["epochs_run"] for r in rows_tight] == [0.5, 0.5]  # 160 samples, minibatch 80: one step of two
    assert all(r["kl_at_stop"] > 1e-12 for r in rows_tight)
    for a, b in zip(off.agent.parameters(), loose.agent.parameters(), strict=True):
        assert torch.equal(a, b)
    with pytest.raises(ConfigError, match="kl_stop"):
        tiny_cfg(kl_stop="iteration").validate()


@pytest.mark.parametrize("agent", ["acmlp", "acmpc"])
@pytest.mark.parametrize("minibatch", [80, 160])  # two steps per epoch (checked before the 2nd) / one (checked after)
def test_rollback_kl_stop_returns_a_policy_within_target_kl(tmp_path, agent, minibatch):
    """kl_stop 'rollback': a step that takes the policy past target_kl is undone. A target the first step already
    exceeds leaves the agent and the optimizer exactly as they were (parameters bit for bit, Adam's step count), logs
    the refused step's KL and a rollback per iteration; with one step per update the check after the update's last
    step does it; a target no step reaches equals the run without a target, bit for bit."""
    import json

    def run(name, target):
        cfg = tiny_cfg(agent=agent, epochs=2, iterations=2, minibatch_size=minibatch, target_kl=target,
                       kl_stop="rollback")
        t = Trainer(cfg, tmp_path / name, quiet=True)
        start = [p.detach().clone() for p in t.agent.parameters()]
        t.train(progress=False)
        return t, start, [json.loads(line) for line in (tmp_path / name / "metrics.jsonl").read_text().splitlines()]

    off = Trainer(tiny_cfg(agent=agent, epochs=2, iterations=2, minibatch_size=minibatch), tmp_path / "off",
                  quiet=True)
    off.train(progress=False)
    loose, _, rows_loose = run("loose", 1e3)
    tight, start, rows_tight = run("tight", 1e-12)
    for a, b in zip(start, tight.agent.parameters(), strict=True):
        assert torch.equal(a, b)  # every step refused: the policy never moved
    assert all(int(st["step"]) == 0 for st in tight.opt.state_dict()["state"].values())
    assert [r["kl_rollback"] for r in rows_tight] == [1.0, 1.0]
    assert [r["epochs_run"] for r in rows_tight] == [0.0, 0.0]
    assert all(r["kl_rejected"] > 1e-12 and r["kl_end"] < r["kl_rejected"] for r in rows_tight)
    assert [r["kl_rollback"] for r in rows_loose] == [0.0, 0.0]
    assert all(r["kl_rejected"] is None and r["kl_end"] >= 0 for r in rows_loose)  # NaN is written as null
    for a, b in zip(off.agent.parameters(), loose.agent.parameters(), strict=True):
        assert torch.equal(a, b)


@pytest.mark.parametrize(("kl", "expected"), [(0.05, 2e-4), (0.021, 2e-4), (0.02, 3e-4), (0.01, 3e-4),
                                              (0.005, 3e-4), (0.0049, 4.5e-4), (0.0, 4.5e-4)])
def test_adaptive_lr_follows_the_step_kl(kl, expected):
    """rsl_rl's rule at desired KL 0.01: / 1.5 above 0.02, x 1.5 below 0.005, unchanged between."""
    from acmpc.ppo import adapt_lr

    assert adapt_lr(3e-4, kl, 0.01) == pytest.approx(expected)


def test_adaptive_lr_stays_in_its_bounds():
    from acmpc.ppo import ADAPTIVE_LR_MAX, ADAPTIVE_LR_MIN, adapt_lr

    assert adapt_lr(ADAPTIVE_LR_MIN, 1.0, 0.01) == ADAPTIVE_LR_MIN
    assert adapt_lr(ADAPTIVE_LR_MAX, 0.0, 0.01) == ADAPTIVE_LR_MAX


def test_adaptive_lr_moves_within_an_update_and_resumes_where_it_stopped(tmp_path):
    """lr_schedule 'adaptive': a desired KL far above any step's raises the LR by 1.5 per step after each update's
    first (2 epochs x 2 minibatches = 3 per update) up to its 1e-2 bound, carried to the next update, saved with the
    optimizer: a resumed run goes on from it and equals the uninterrupted one."""
    import json

    cfg = dict(iterations=3, lr_schedule="adaptive", desired_kl=1e3)  # the largest allowed: above every step's KL
    full = Trainer(tiny_cfg(**cfg), tmp_path / "full", quiet=True)
    full.train(progress=False)
    rows = [json.loads(line) for line in (tmp_path / "full" / "metrics.jsonl").read_text().splitlines()]
    lr0 = tiny_cfg().lr
    assert [r["lr"] for r in rows] == pytest.approx([lr0 * 1.5 ** 3, lr0 * 1.5 ** 6, 1e-2])  # then the bound
    part = Trainer(tiny_cfg(**cfg), tmp_path / "part", quiet=True)
    part.train(progress=False, stop_after=2)
    del part
    resumed = Trainer(tiny_cfg(**cfg), tmp_path / "part", resume=True, quiet=True)
    assert resumed.opt.param_groups[0]["lr"] == pytest.approx(lr0 * 1.5 ** 6)
    resumed.train(progress=False)
    for a, b in zip(full.agent.state_dict().values(), resumed.agent.state_dict().values(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    with pytest.raises(ConfigError, match="desired_kl"):
        tiny_cfg(desired_kl=0.0).validate()
    with pytest.raises(ConfigError, match="lr_schedule"):
        tiny_cfg(lr_schedule="cosine").validate()
