"""``quadrace fly-check``'s table (hil.fly_check.summarize): one row per flight folder, read from result.json."""

import json

from hil.fly_check import CheckFlight, summarize, table_md


def test_a_row_has_our_lap_px4s_lap_and_the_ulog_difference(tmp_path):
    """The row names our lap (simulation clock), PX4's own lap from its ULog and the mean position difference of
    the two logs under the keys ``compare_with_flight`` writes; a clean lap passes."""
    result = {"gates_passed": 8, "gates_total": 8, "lap_times": [3.6412], "gate_clearance": {"min": 0.31, "mean": 0.4},
              "max_tilt_deg": 95.0, "trigger": None, "crashed": False, "landed": True,
              "ulog_compare": {"px4_lap_s": 3.63871, "position_diff_mean_m": 0.10449, "clock_shift_s": 0.2}}
    (tmp_path / "result.json").write_text(json.dumps(result))
    row = summarize(CheckFlight("circle_acmpc_estimate", "circle", "px4"), tmp_path, 0, 60.0)
    assert (row["lap_s"], row["px4_lap_s"], row["ulog_diff_m"]) == (3.641, 3.639, 0.104)
    assert row["pass"] and row["card_lap_s"] is not None
    assert "px4_lap_s" in table_md([row]).splitlines()[0]
    del result["ulog_compare"]
    (tmp_path / "result.json").write_text(json.dumps(result))
    row = summarize(CheckFlight("circle_acmpc_estimate", "circle", "px4"), tmp_path, 0, 60.0)
    assert row["px4_lap_s"] is None and row["ulog_diff_m"] is None  # no ULog: no PX4 lap, not a failure
    assert row["pass"]
