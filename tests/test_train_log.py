"""Training logs: piped output gets plain progress lines (not \\r-joined bar updates); metrics are strict JSON."""

import io
import json

import pytest

from acmpc.train_log import PROGRESS_FIELDS, TrainingLog


def _row(it: int) -> dict:
    row = {key: 1.5 for _, key, _ in PROGRESS_FIELDS}
    return row | {"iteration": it, "samples": 25_000 * it, "best_lap_time": float("nan")}


def test_a_pipe_gets_one_plain_line_about_every_5_percent(tmp_path):
    out = io.StringIO()  # not a terminal
    log = TrainingLog(tmp_path, 0, 40, 0, show=True, stream=out)
    for it in range(1, 41):
        log.write(_row(it))
    log.close()
    lines = out.getvalue().splitlines()
    assert len(lines) == 20 and "\r" not in out.getvalue()
    assert lines[0].startswith("iteration 2/40 (0.05 M samples): sps 2") and "min left" in lines[0]
    assert lines[-1].startswith("iteration 40/40")
    rows = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) == 40 and rows[0]["best_lap_time"] is None  # NaN is written as null


def test_quiet_log_prints_nothing(tmp_path):
    out = io.StringIO()
    log = TrainingLog(tmp_path, 0, 4, 0, show=False, stream=out)
    for it in range(1, 5):
        log.write(_row(it))
    log.close()
    assert out.getvalue() == ""


def test_tensorboard_has_each_iteration_once_after_a_kill_and_resume(tmp_path):
    """Stopped after iteration 3 with the last checkpoint at 2 (as a kill leaves it), then resumed: TensorBoard
    holds every step once per tag, and at step 3 the resumed run's value (the one in metrics.jsonl)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from tiny_configs import tiny_cfg

    from acmpc.ppo import Trainer

    cfg = dict(iterations=4, checkpoint_every=2)
    Trainer(tiny_cfg(**cfg), tmp_path / "r", quiet=True).train(progress=False, stop_after=3)
    resumed = Trainer(tiny_cfg(**cfg), tmp_path / "r", resume=True, quiet=True)
    assert resumed.iteration == 2
    resumed.train(progress=False)
    rows = [json.loads(x) for x in (tmp_path / "r" / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [1, 2, 3, 4]
    acc = EventAccumulator(str(tmp_path / "r" / "tb"))
    acc.Reload()
    assert len(list((tmp_path / "r" / "tb").glob("events.out.tfevents.*"))) == 2  # one file per session
    tags = acc.Tags()["scalars"]
    assert "reward_mean" in tags
    for tag in tags:
        events = acc.Scalars(tag)
        assert [e.step for e in events] == [r["samples"] for r in rows if isinstance(r.get(tag), float)], tag
    assert [e.value for e in acc.Scalars("reward_mean")] == [pytest.approx(r["reward_mean"], rel=1e-6) for r in rows]
