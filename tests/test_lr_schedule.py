"""The learning-rate schedule is a function of samples, not of the configured run length."""

import pytest

from acmpc.config import TrainConfig
from quadrace import ConfigError


def test_lr_by_samples_ignores_the_configured_length():
    short, long = TrainConfig(iterations=10), TrainConfig(iterations=1000)
    for samples in (0, 1_000_000, 4_000_000, 19_999_999):
        assert short.learning_rate(samples, 5) == long.learning_rate(samples, 5)
    c = TrainConfig()
    assert c.learning_rate(0, 0) == c.lr
    assert c.learning_rate(10_000_000, 0) == pytest.approx(0.5 * (c.lr + c.lr_final))
    assert c.learning_rate(c.lr_anneal_samples, 0) == pytest.approx(c.lr_final)
    assert c.learning_rate(10 * c.lr_anneal_samples, 0) == pytest.approx(c.lr_final)  # constant after


def test_lr_over_the_run_is_the_previous_schedule():
    c = TrainConfig(iterations=100, lr_anneal_samples=None)
    assert c.learning_rate(123, 50) == pytest.approx(c.lr + 0.5 * (c.lr_final - c.lr))


def test_old_checkpoints_keep_their_schedule_and_distribution():
    c = TrainConfig.from_checkpoint({"agent": "acmlp"}, source="old")
    assert c.lr_anneal_samples is None and c.squash == "tanh_mean" and c.log_std_init == -0.5
    assert TrainConfig(agent="acmlp").log_std_init == 0.0 and TrainConfig(agent="acmpc").log_std_init == -1.2


def test_bad_schedule_value():
    with pytest.raises(ConfigError, match="lr_anneal_samples"):
        TrainConfig(lr_anneal_samples=0).validate()
