"""Keeping the best policy of a run (``select_every``, ``acmpc/checkpoint_selection.py``)."""

from __future__ import annotations

import functools
import json
import math

import numpy as np
import pytest
import torch
from tiny_configs import tiny_cfg

from acmpc.checkpoint_selection import BEST_DIR, best_after_resume, is_better, score
from acmpc.evaluate import evaluate
from acmpc.ppo import Trainer
from quadrace import ConfigError

tiny_cfg = functools.partial(tiny_cfg, eval_episodes=4, select_episodes=6)


def test_score_orders_success_then_lap_and_keeps_the_older_on_ties():
    a = {"success": 1.0, "lap": 3.5}
    assert score(1.0, 3.5) > score(1.0, 3.6) > score(0.9, 2.0) > score(0.9, math.nan)
    assert is_better(a, None)
    assert is_better({"success": 1.0, "lap": 3.4}, a)
    assert not is_better({"success": 1.0, "lap": 3.5}, a)  # a tie keeps the older
    assert not is_better({"success": 0.98, "lap": 2.0}, a)
    assert is_better({"success": 0.1, "lap": math.nan}, {"success": 0.0, "lap": math.nan})
    assert is_better({"success": 0.0, "lap": math.nan, "return": 5.0}, {"success": 0.0, "lap": math.nan, "return": 4.0})


@pytest.mark.parametrize("agent", ["acmlp", "acmpc"])
def test_selection_does_not_change_training(tmp_path, agent):
    """Same seed with and without selection evals: the same networks after training (the eval restores the
    torch RNG and touches neither the normalizer nor the training drones)."""
    plain = Trainer(tiny_cfg(agent=agent), tmp_path / "plain", quiet=True)
    plain.train(progress=False)
    sel = Trainer(tiny_cfg(agent=agent, select_every=1), tmp_path / "sel", quiet=True)
    sel.train(progress=False)
    for (k, a), (_, b) in zip(plain.agent.state_dict().items(), sel.agent.state_dict().items(), strict=True):
        assert torch.equal(a, b), k
    assert all("select_success" not in r for r in plain.history)
    assert not (tmp_path / "plain" / BEST_DIR).exists()


def test_best_folder_is_the_argmax_of_the_logged_selection_evals(tmp_path):
    run = tmp_path / "run"
    tr = Trainer(tiny_cfg(select_every=1, iterations=4), run, quiet=True)
    tr.train(progress=False)
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    sel = [r for r in rows if "select_success" in r]
    assert [r["iteration"] for r in sel] == [1, 2, 3, 4]
    lap = [math.nan if r["select_lap"] is None else r["select_lap"] for r in sel]
    best_i = max(range(len(sel)),  # the first of equals
                 key=lambda i: (score(sel[i]["select_success"], lap[i], sel[i]["select_return"]), -i))
    info = json.loads((run / BEST_DIR / "best.json").read_text())
    assert info["iteration"] == sel[best_i]["iteration"] == tr.best_selection["iteration"]
    assert info["success"] == sel[best_i]["select_success"] and info["seed"] == 777
    assert len({r["select_return"] for r in sel}) > 1  # the evals differ: the argmax is a real choice
    # RUN/best is a policy folder: it evaluates like a run, and the selection's own eval is reproduced by it
    s = evaluate(run / BEST_DIR, episodes=6, seed=777, plots=False)
    assert s["success_rate"] == info["success"] and s["return_mean"] == pytest.approx(info["return"], rel=1e-6)
    assert np.isfinite(s["return_mean"])


def test_a_selected_policy_does_not_resume_and_a_run_keeps_its_best_across_a_resume(tmp_path):
    run = tmp_path / "run"
    part = Trainer(tiny_cfg(select_every=1, iterations=4), run, quiet=True)
    part.train(progress=False, stop_after=2)
    before = part.best_selection
    resumed = Trainer(tiny_cfg(select_every=1, iterations=4), run, resume=True, quiet=True)
    got = resumed.best_selection
    assert {k: got[k] for k in ("iteration", "samples", "success")} == \
        {k: before[k] for k in ("iteration", "samples", "success")}
    assert got["lap"] == before["lap"] or (math.isnan(got["lap"]) and math.isnan(before["lap"]))
    with pytest.raises(ConfigError, match="policy only and does not resume"):
        Trainer(tiny_cfg(select_every=1, iterations=4), run / BEST_DIR, resume=True, quiet=True)


def test_best_json_newer_than_the_checkpoint_is_kept(tmp_path):
    (tmp_path / BEST_DIR).mkdir()
    ckpt_best = {"iteration": 2, "samples": 320, "success": 0.5, "lap": math.nan, "gates": 1.0, "return": 3.0}
    newer = {"iteration": 3, "samples": 480, "success": 0.75, "lap": None, "gates": 1.0, "return": 2.0}
    (tmp_path / BEST_DIR / "best.json").write_text(json.dumps(newer))
    got = best_after_resume(tmp_path, ckpt_best)
    assert got["iteration"] == 3 and math.isnan(got["lap"])
    (tmp_path / BEST_DIR / "best.json").write_text("{torn")
    assert best_after_resume(tmp_path, ckpt_best) is ckpt_best


def test_select_episodes_must_be_positive():
    with pytest.raises(ConfigError, match="select_episodes"):
        tiny_cfg(select_episodes=0).validate()
    with pytest.raises(ConfigError, match="select_every"):
        tiny_cfg(select_every=-1).validate()


def test_train_command_names_the_selected_policy_and_refuses_to_resume_it(tmp_path):
    from click.testing import CliRunner

    from cli import main

    run = tmp_path / "run"
    args = ["train", "--track", "hover", "--agent", "acmlp", "--drones", "4", "--n-steps", "10", "--minibatch", "20",
            "--epochs", "1", "--iterations", "2", "--hidden", "8", "--eval-episodes", "2", "--select-every", "1",
            "--select-episodes", "4", "--out", str(run)]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 0, res.output
    assert f"-> {run}/best (quadrace eval {run}/best --matrix)" in res.output
    # the run's final eval flies the selected policy, not the last iterate (a late collapse cannot ship)
    assert json.loads((run / "eval.json").read_text())["run"] == str(run / BEST_DIR)
    assert f"eval of {run / BEST_DIR} " in res.output
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run / "tb"))  # the final eval in TensorBoard too, at the run's last step
    acc.Reload()
    final = json.loads((run / "eval.json").read_text())["success_rate"]
    assert [(e.step, e.value) for e in acc.Scalars("eval/final_success")] == [(2 * 4 * 10, pytest.approx(final))]
    res = CliRunner().invoke(main, ["train", "--resume", str(run / BEST_DIR), "--iterations", "3"])
    assert res.exit_code == 2 and "does not resume" in res.output
