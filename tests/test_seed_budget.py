"""A seed folder of a multi-seed job (and of every learning-curve study) at another budget than asked: a shorter,
finished run is trained on to the new budget (and equals a run given that budget from the start), a longer one is
refused instead of being reported as the shorter budget's result."""

from __future__ import annotations

import json

import pytest

from acmpc.config import TrainConfig
from acmpc.seeds import train_seeds
from quadrace import ConfigError

SPI = 8 * 20  # samples per iteration of tiny_cfg


def tiny_cfg(**kw) -> TrainConfig:
    base = dict(track="hover", agent="acmlp", drones=8, n_steps=20, minibatch_size=80, epochs=2, iterations=1,
                hidden=[16, 16], checkpoint_every=1, seed=3, eval_episodes=2)
    base.update(kw)
    return TrainConfig(**base)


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


def test_a_longer_run_is_refused_and_an_iteration_annealed_one_is_not_extended(tmp_path):
    train_seeds(tiny_cfg(iterations=2), [0], tmp_path / "long", progress=False)
    with pytest.raises(ConfigError, match=r"s0: trained for 2 iterations .* more than the 1 asked for"):
        train_seeds(tiny_cfg(iterations=1), [0], tmp_path / "long", progress=False)
    old = tiny_cfg(iterations=1, lr_anneal_samples=None)
    train_seeds(old, [0], tmp_path / "old", progress=False)
    with pytest.raises(ConfigError, match="lr_anneal_samples: null"):
        train_seeds(tiny_cfg(iterations=2, lr_anneal_samples=None), [0], tmp_path / "old", progress=False)
    assert (tmp_path / "old" / "s0" / "eval.json").exists()  # the refused folder is left as it was
