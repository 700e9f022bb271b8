"""Training logs: piped output gets plain progress lines (not \\r-joined bar updates); metrics are strict JSON."""

import io
import json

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
