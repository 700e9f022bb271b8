"""Training logs: piped output gets plain progress lines (not \\r-joined bar updates); metrics are strict JSON;
TensorBoard tags are grouped, a fresh run writes its hyperparameters once, a resume continues the event stream."""

import io
import json

import pytest

from acmpc.train_log import DEFAULT_GROUP, PROGRESS_FIELDS, TAG_GROUPS, TrainingLog, tb_tag, write_final_eval

GROUPS = {g for g, _ in TAG_GROUPS} | {DEFAULT_GROUP}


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


@pytest.mark.parametrize(("key", "tag"), [
    ("reward_progress", "reward/progress"), ("reward_mean", "reward/mean"), ("success_rate", "train/success_rate"),
    ("best_lap_time", "train/best_lap_time"), ("kl", "ppo/kl"), ("kl_max", "ppo/kl_max"), ("std_wx", "ppo/std_wx"),
    ("grad_norm_actor_max", "ppo/grad_norm_actor_max"), ("mpc_solve_ms", "mpc/solve_ms"),
    ("update_mpc_active_u0", "mpc/update_mpc_active_u0"), ("costmap_z_min", "mpc/costmap_z_min"),
    ("select_success", "eval/select_success"), ("final_lap", "eval/final_lap"), ("update_s", "perf/update_s"),
    ("samples_per_s", "perf/samples_per_s"), ("a_new_key", "train/a_new_key")])
def test_each_key_has_a_group(key, tag):
    assert tb_tag(key) == tag


def _events(tb_dir, tag: str) -> list:
    """Every event in the folder's files with a summary value named ``tag`` (EventAccumulator keeps no hparams)."""
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader

    return [e for f in sorted(tb_dir.glob("events.out.tfevents.*")) for e in EventFileLoader(str(f)).Load()
            if any(v.tag == tag for v in e.summary.value)]


def test_tensorboard_has_each_iteration_once_after_a_kill_and_resume(tmp_path):
    """Stopped after iteration 3 with the last checkpoint at 2 (as a kill leaves it), then resumed: TensorBoard
    holds every step once per tag, and at step 3 the resumed run's value (the one in metrics.jsonl). Every tag is
    in a group; the hyperparameters are there once (the resume does not write them again)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from tensorboard.plugins.hparams.metadata import SESSION_START_INFO_TAG, parse_session_start_info_plugin_data
    from tiny_configs import tiny_cfg

    from acmpc.ppo import Trainer

    cfg = dict(iterations=4, checkpoint_every=2, select_every=4, select_episodes=2)
    Trainer(tiny_cfg(**cfg), tmp_path / "r", quiet=True).train(progress=False, stop_after=3)
    resumed = Trainer(tiny_cfg(**cfg), tmp_path / "r", resume=True, quiet=True)
    assert resumed.iteration == 2
    resumed.train(progress=False)
    rows = [json.loads(x) for x in (tmp_path / "r" / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [1, 2, 3, 4]
    tb_dir = tmp_path / "r" / "tb"
    acc = EventAccumulator(str(tb_dir))
    acc.Reload()
    assert len(list(tb_dir.glob("events.out.tfevents.*"))) == 2  # one file per session
    tags = acc.Tags()["scalars"]
    assert {"reward/mean", "reward/state", "reward/crash", "train/success_rate", "ppo/kl", "mpc/solve_ms",
            "perf/samples_per_s", "eval/select_success"} <= set(tags)
    assert all(tag.split("/")[0] in GROUPS for tag in tags), tags
    key_of = {tb_tag(k): k for r in rows for k in r}
    assert len(key_of) == len({k for r in rows for k in r})  # no two keys share a tag
    for tag in tags:
        events = acc.Scalars(tag)
        assert [e.step for e in events] == [r["samples"] for r in rows if isinstance(r.get(key_of[tag]), float)], tag
    assert [e.value for e in acc.Scalars("reward/mean")] == [pytest.approx(r["reward_mean"], rel=1e-6) for r in rows]
    starts = _events(tb_dir, SESSION_START_INFO_TAG)
    assert len(starts) == 1
    value = next(v for v in starts[0].summary.value if v.tag == SESSION_START_INFO_TAG)
    hparams = parse_session_start_info_plugin_data(value.metadata.plugin_data.content).hparams
    assert hparams["drones"].number_value == 8 and hparams["track"].string_value == "hover"
    assert hparams["hidden"].string_value == "[16, 16]"  # a list as text


def test_the_final_eval_goes_to_the_eval_group_at_the_given_step(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    write_final_eval(tmp_path, 480, {"success_rate": 0.75, "lap_time_mean": None, "gates_passed_mean": 3.0,
                                     "mean_speed": 4.5, "return_mean": 12.0})
    acc = EventAccumulator(str(tmp_path / "tb"))
    acc.Reload()
    assert set(acc.Tags()["scalars"]) == {"eval/final_success", "eval/final_gates", "eval/final_speed",
                                          "eval/final_return"}  # no lap time: none logged
    assert [(e.step, e.value) for e in acc.Scalars("eval/final_success")] == [(480, 0.75)]
