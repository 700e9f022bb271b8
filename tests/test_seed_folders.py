"""Seed folders of a multi-seed job (and of every learning-curve study). At another budget than asked: a shorter,
finished run is trained on to the new budget (and equals a run given that budget from the start), a longer one is
refused instead of being reported as the shorter budget's result. Copied from another job: only a finished run of
the same config and seed, into a folder without a run of its own, and the source stays as it was."""

from __future__ import annotations

import functools
import json

import pytest
from tiny_configs import tiny_cfg

from acmpc.seeds import COPIED_NAME, copy_finished_runs, train_seeds
from quadrace import ConfigError

SPI = 8 * 20  # samples per iteration of tiny_cfg


tiny_cfg = functools.partial(tiny_cfg, iterations=1, eval_episodes=2)


def _metrics(run) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def test_a_finished_shorter_run_is_trained_on_and_equals_the_longer_run(tmp_path):
    train_seeds(tiny_cfg(iterations=1), [0], tmp_path / "ext", progress=False)
    row = train_seeds(tiny_cfg(iterations=3), [0], tmp_path / "ext", progress=False)["rows"][0]
    run = tmp_path / "ext" / "s0"
    assert row["samples"] == 3 * SPI and row["extended_from_samples"] == [SPI]
    assert json.loads((run / f"eval_{SPI}_samples.json").read_text())["samples"] == SPI  # the shorter eval kept
    assert [r["iteration"] for r in _metrics(run)] == [1, 2, 3]
    fresh = train_seeds(tiny_cfg(iterations=3), [0], tmp_path / "fresh", progress=False)["rows"][0]
    assert "extended_from_samples" not in fresh
    for a, b in zip(_metrics(run), _metrics(tmp_path / "fresh" / "s0"), strict=True):
        assert a["reward_mean"] == pytest.approx(b["reward_mean"], rel=1e-5)
        assert a["lr"] == pytest.approx(b["lr"])  # the LR follows the sample count, not the budget
    again = train_seeds(tiny_cfg(iterations=3), [0], tmp_path / "ext", progress=False)["rows"][0]
    assert again["samples"] == 3 * SPI and again["extended_from_samples"] == [SPI]  # finished: reused as is
    # TensorBoard: the final eval of each budget once (the reuse adds none), at the samples it was taken at
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run / "tb"))
    acc.Reload()
    shorter = json.loads((run / f"eval_{SPI}_samples.json").read_text())["eval_success_rate"]
    assert [(e.step, e.value) for e in acc.Scalars("eval/final_success")] == [
        (SPI, pytest.approx(shorter)), (3 * SPI, pytest.approx(row["eval_success_rate"]))]


def test_a_longer_run_is_refused_and_an_iteration_annealed_one_is_not_extended(tmp_path):
    train_seeds(tiny_cfg(iterations=2), [0], tmp_path / "long", progress=False)
    with pytest.raises(ConfigError, match=r"s0: trained for 2 iterations .* more than the 1 asked for"):
        train_seeds(tiny_cfg(iterations=1), [0], tmp_path / "long", progress=False)
    old = tiny_cfg(iterations=1, lr_anneal_samples=None)
    train_seeds(old, [0], tmp_path / "old", progress=False)
    with pytest.raises(ConfigError, match="lr_anneal_samples: null"):
        train_seeds(tiny_cfg(iterations=2, lr_anneal_samples=None), [0], tmp_path / "old", progress=False)
    assert (tmp_path / "old" / "s0" / "eval.json").exists()  # the refused folder is left as it was


def test_finished_runs_of_the_same_config_and_seed_are_copied_and_the_source_is_left_alone(tmp_path):
    src = tmp_path / "src"
    train_seeds(tiny_cfg(iterations=1), [0, 1], src, progress=False)
    (tmp_path / "dst" / "s1").mkdir(parents=True)
    (tmp_path / "dst" / "s1" / "metrics.jsonl").write_text("")  # s1 has a run of its own (killed): never replaced
    made = copy_finished_runs(tiny_cfg(iterations=2), [0, 1, 2], tmp_path / "dst", [tmp_path], log=lambda *_: None)
    assert made == [(str(src / "s0"), str(tmp_path / "dst" / "s0"))]  # s2: no run of seed 2 anywhere
    assert (tmp_path / "dst" / "s0" / COPIED_NAME).read_text().strip() == str((src / "s0").resolve())
    row = train_seeds(tiny_cfg(iterations=2), [0], tmp_path / "dst", progress=False)["rows"][0]
    assert row["samples"] == 2 * SPI and row["extended_from_samples"] == [SPI]  # the copy is trained on...
    assert row["copied_from"] == str((src / "s0").resolve())
    assert len(_metrics(src / "s0")) == 1  # ... the source is not
    assert json.loads((src / "s0" / "eval.json").read_text())["samples"] == SPI
    for other in (dict(hidden=[8]), dict(eval_episodes=3), dict(iterations=1, seed=0, lr_anneal_samples=None)):
        assert copy_finished_runs(tiny_cfg(**other), [1], tmp_path / f"none{len(other)}", [src],
                                  log=lambda *_: None) == []
    longer = copy_finished_runs(tiny_cfg(iterations=2), [0], tmp_path / "again", [tmp_path / "dst"],
                                log=lambda *_: None)  # the 2-iteration copy matches a 2-iteration ask...
    assert longer == [(str(tmp_path / "dst" / "s0"), str(tmp_path / "again" / "s0"))]
    assert copy_finished_runs(tiny_cfg(iterations=1), [0], tmp_path / "short", [tmp_path / "dst"],
                              log=lambda *_: None) == []  # ... not a 1-iteration one (it cannot be shortened)
