"""Per-iteration update diagnostics (acmpc.update_diagnostics): hand-computed values, and the tags reaching
TensorBoard in a tiny training run."""

import math
from types import SimpleNamespace

import pytest
import torch
from tiny_configs import tiny_cfg

from acmpc.distributed import DistContext
from acmpc.ppo import Trainer
from acmpc.train_log import tb_tag
from acmpc.update_diagnostics import UpdateDiagnostics, grad_norm

UPDATE_KEYS = ("kl_max", "ratio_min", "ratio_max", "grad_norm", "grad_norm_max", "grad_norm_actor",
               "grad_norm_actor_max", "grad_norm_critic", "grad_norm_critic_max", "action_mean_saturated")
MPC_KEYS = ("update_mpc_nonconvergence", "update_mpc_active_u0", "costmap_z_min", "costmap_z_max",
            "costmap_z_saturated", "mpc_active_u0", "mpc_nonconvergence_rate")


def test_hand_computed_values():
    net = torch.nn.Linear(2, 1)
    diag = UpdateDiagnostics(SimpleNamespace(costmap=SimpleNamespace(net=net)))
    with torch.no_grad():
        net.bias.fill_(2.5)
    net(torch.tensor([[0.0, 0.0]]))  # output = bias: recorded by the hook
    with torch.no_grad():
        net.weight.zero_()
        net.bias.fill_(-7.0)
    net(torch.zeros(3, 2))
    N, B, nu = 2, 2, 4
    active = torch.zeros(N, B, nu, dtype=torch.bool)
    active[0, 0, :3] = True  # 3 of the 8 first-stage inputs
    active[1] = True  # later stages do not count
    mean = torch.tensor([[0.5, 1.0, -0.9995, 0.0], [0.0, 0.998, 0.0, -1.0]])  # 3 of 8 at |mean| >= 0.999
    out = SimpleNamespace(converged=torch.tensor([True, False]), failed=torch.tensor([False, False]), active=active,
                          mean=mean)
    diag.step(torch.log(torch.tensor([0.5, 1.0, 2.0])), 0.1, out)
    diag.step(torch.log(torch.tensor([1.5, 0.8])), 0.3, out)
    diag.gradients(3.0, 2.0, 1.0)
    diag.gradients(5.0, 4.0, 0.5)
    diag.close()
    net(torch.full((1, 2), 100.0))  # after close: not recorded
    s = diag.summary(DistContext())
    assert s["kl_max"] == pytest.approx(0.3)
    assert s["ratio_min"] == pytest.approx(0.5) and s["ratio_max"] == pytest.approx(2.0)
    assert s["grad_norm"] == 4.0 and s["grad_norm_max"] == 5.0
    assert s["grad_norm_actor"] == 3.0 and s["grad_norm_actor_max"] == 4.0
    assert s["grad_norm_critic"] == 0.75 and s["grad_norm_critic_max"] == 1.0
    assert s["update_mpc_nonconvergence"] == 0.5 and s["update_mpc_active_u0"] == 3 / 8
    assert s["action_mean_saturated"] == 3 / 8
    assert s["costmap_z_max"] == 2.5 and s["costmap_z_min"] == -7.0
    assert s["costmap_z_saturated"] == 3 / 4  # 3 of the 4 outputs at -7 (|z| > 5), none of the 100s


def test_grad_norm_is_the_two_norm_over_parameters():
    a, b, c = (torch.nn.Parameter(torch.zeros(n)) for n in (2, 3, 1))
    a.grad, b.grad = torch.tensor([3.0, 0.0]), torch.tensor([0.0, 4.0, 12.0])
    assert grad_norm([a, b, c]) == pytest.approx(13.0)  # c has no gradient: 0
    assert grad_norm([c]) == 0.0


def _tb_scalars(folder):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(folder))
    acc.Reload()
    return {tag: [e.value for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


@pytest.mark.parametrize("agent", ["acmpc", "acmlp"])
def test_diagnostics_reach_tensorboard(tmp_path, agent):
    """Two tiny iterations: every diagnostic tag is in tb/ once per iteration, with consistent values."""
    tr = Trainer(tiny_cfg(agent=agent, iterations=2), tmp_path / "r", quiet=True)
    rows = tr.train(progress=False)
    tb = _tb_scalars(tmp_path / "r" / "tb")
    keys = UPDATE_KEYS + (MPC_KEYS if agent == "acmpc" else ())
    for k in keys:
        assert len(tb.get(tb_tag(k), [])) == 2, k  # grouped tags: mpc/..., ppo/...
    for row in rows:
        assert row["kl_max"] >= row["kl"] - 1e-9
        # the first minibatch's ratios are 1 (to round-off), so the extremes bracket 1
        assert 0.0 < row["ratio_min"] <= 1.0 + 1e-5 and row["ratio_max"] >= 1.0 - 1e-5
        assert row["grad_norm_max"] >= row["grad_norm"] > 0.0
        assert row["grad_norm_actor"] > 0.0 and row["grad_norm_critic"] > 0.0
        # the total is the norm over actor, critic and log-std together: at least either part (step by step, so
        # at least the parts' means over the steps)
        assert row["grad_norm"] >= max(row["grad_norm_actor"], row["grad_norm_critic"]) - 1e-6
        if agent == "acmpc":
            assert 0.0 <= row["update_mpc_active_u0"] <= 1.0 and 0.0 <= row["mpc_active_u0"] <= 1.0
            assert 0.0 <= row["update_mpc_nonconvergence"] <= 1.0
            assert row["costmap_z_min"] <= row["costmap_z_max"] and 0.0 <= row["costmap_z_saturated"] <= 1.0
        else:
            assert "costmap_z_min" not in row and math.isnan(row["mpc_active_u0"])


def test_kl_sources_records_every_minibatch_of_the_update_it_replays(tmp_path, capsys):
    """``acmpc.studies.kl_sources`` (the tool behind docs/training.md's blow-up analysis): one record per
    minibatch, and its recorded update is the one the trainer would have run (same KL as a plain resumed run)."""
    import json
    import shutil

    from acmpc.studies.kl_sources import main

    cfg = tiny_cfg(agent="acmpc", iterations=3, checkpoint_every=1)
    tr = Trainer(cfg, tmp_path / "run", quiet=True)
    tr.train(progress=False, stop_after=1)
    shutil.copytree(tmp_path / "run", tmp_path / "plain")
    plain = Trainer(cfg, tmp_path / "plain", resume=True, quiet=True).train(progress=False, stop_after=1)[-1]
    main([str(tmp_path / "run"), str(tmp_path / "copy")])
    lines = [json.loads(s) for s in capsys.readouterr().out.splitlines()]
    head, records = lines[0], lines[1:]
    mb = min(cfg.minibatch_size, cfg.drones * cfg.n_steps)
    assert len(records) == cfg.epochs * ((cfg.drones * cfg.n_steps) // mb)
    assert head["kl"] == pytest.approx(plain["kl"], rel=1e-6, abs=1e-9)
    assert {"kl", "ratio_min", "edge_share", "loc_shift_sigma_max", "most_moved_old_mean"} <= set(records[0])
