"""Study bookkeeping (quadrace study table1 in its tiny form): schema, resume skips finished cells, refusals."""

import json
import math

import pytest

from quadrace import ConfigError


def test_table1_tiny_writes_its_table_and_resumes_without_recomputing(tmp_path):
    pytest.importorskip("casadi")
    from acmpc.studies.table1 import CONTROLLERS, SETTINGS, run_table1

    out = tmp_path / "t1"
    kw = {"episodes": 2, "start_cube": 0.5, "chunk": 2, "only": ["mpc"], "nodes": 8, "log": lambda *_: None,
          "protocol": "nominal"}
    res = run_table1(out, {}, **kw)
    cells = json.loads((out / "table1.json").read_text())["cells"]
    assert set(cells) == {f"mpc/{s}" for s in SETTINGS}
    for c in cells.values():
        assert 0.0 <= c["success_rate"] <= 1.0 and c["episodes"] == 2 and c["mean_speed"] >= 0
    md = (out / "table1.md").read_text()
    assert md.count("\n| ") == 2 * len(CONTROLLERS) and "MPC (paper) | 64.94" in md and "MPC (ours) | " in md
    assert res["references"]["vertical"]["lap_time"] > 0
    # a rerun with the same settings reuses every cell (nothing flown: the wall times stay)
    again = run_table1(out, {}, **kw)
    assert {k: v["wall_s"] for k, v in again["cells"].items()} == {k: v["wall_s"] for k, v in cells.items()}
    with pytest.raises(ConfigError, match="other settings"):
        run_table1(out, {}, **{**kw, "episodes": 3})
    with pytest.raises(ConfigError, match="no such run folder"):
        run_table1(tmp_path / "t2", {("acmpc", "horizontal"): str(tmp_path / "nope")}, **kw)


def test_table1_tracking_settings_reach_the_model_based_cells_and_are_part_of_the_settings(tmp_path):
    pytest.importorskip("casadi")
    from acmpc.baselines.tracking_mpc import TrackingSettings
    from acmpc.studies.table1 import run_table1

    kw = {"episodes": 1, "start_cube": 0.5, "chunk": 1, "only": ["mpc"], "nodes": 8, "log": lambda *_: None,
          "protocol": "nominal"}
    loop = TrackingSettings(model="ctbr_loop", thrust_fraction=0.95, thrust_lead=0.033)
    res = run_table1(tmp_path / "loop", {}, tracking=loop, **kw)
    assert {c["mpc_model"] for c in res["cells"].values()} == {"ctbr_loop"}
    assert all(c["mpc_lead"] == [0.033, 0.0] for c in res["cells"].values())
    assert "model ctbr_loop, collective bound 0.95" in res["markdown"]
    with pytest.raises(ConfigError, match="other settings"):  # the default settings are another table
        run_table1(tmp_path / "loop", {}, **kw)


def test_gust_acts_only_inside_its_band():
    import numpy as np

    from acmpc.studies.table1 import gust_disturbance
    from quadrace.drone import load_drone
    from quadrace.sim import Simulator
    from quadrace.track import load_track

    sim = Simulator(load_drone("4s"), load_track("vertical"), 2)
    sim.disturbances = [gust_disturbance()]
    sim.set_state(np.arange(2), np.array([[0.0, 0, 9.0], [3.0, 3, 12.0]]), np.tile([1.0, 0, 0, 0], (2, 1)),
                  np.zeros((2, 3)), np.zeros((2, 3)))
    for _ in range(10):
        sim.step(np.tile([9.81, 0, 0, 0], (2, 1)))
    v = sim.qvel[:, :3]
    assert v[0, 0] > 0.2 * 11.5 / 0.752 * 0.5 and abs(v[1, 0]) < 1e-6  # +x push in the band, none above it


def _spy_evaluations(monkeypatch, fake=None):
    """Record every evaluate_controller call of a study (and fly it, or return ``fake(name, **kw)``)."""
    import acmpc.evaluate as ev

    calls, real = [], ev.evaluate_controller

    def spy(name, **kw):
        calls.append({"name": name, **kw})
        return fake(name, **kw) if fake else real(name, **kw)

    monkeypatch.setattr(ev, "evaluate_controller", spy)
    return calls


def _fake_summary(name, **kw):
    return {"success_rate": 0.5, "mean_speed": 1.0, "lap_time_mean": None, "gates_passed_mean": 1.0, "crashes": {},
            "mpc_failures": 0, "controller_ms_per_step": 0.1, "episodes": kw["episodes"],
            "aero_model": kw["aero"] or "nominal", "start_cube": kw["start_cube"]}


def test_table1_paper_protocol_settings_reach_every_cell_and_seeds_resume(tmp_path, monkeypatch):
    """The default protocol: every cell (model-based and each seed's) flown on the realistic world from the 3 m
    cube, the gust along each of +x, -x, +y, -y; each cell records them; a rerun flies nothing, one more seed
    flies only its own cells, and the table gives each seed's value and their mean +- std. (The learned cells
    are flown for real; the model-based ones' evaluations are recorded and answered, their planner left out.)"""
    import numpy as np

    import acmpc.evaluate as ev
    import acmpc.studies.table1 as t1
    from acmpc.studies.table1 import GUST_DIRECTIONS, run_table1

    tmp_path = tmp_path.resolve()  # (the cells name their runs resolved)
    h0, h1, v0 = (_tiny_run(tmp_path / n, seed=i, track=t)
                  for n, i, t in (("h0", 0, "horizontal"), ("h1", 1, "horizontal"), ("v0", 0, "vertical")))
    real = ev.evaluate_controller
    calls = _spy_evaluations(monkeypatch, lambda name, **kw: (
        _fake_summary(name, **kw) if name in ("mpc", "l1mpc") else real(name, **kw)))
    monkeypatch.setattr(t1, "_references", lambda *a: {"horizontal": ("h.npz", 3.0), "vertical": ("v.npz", 4.0)})
    kw = {"episodes": 2, "chunk": 2, "log": lambda *_: None}
    runs = {("acmlp", "horizontal"): [h0], ("acmlp", "vertical"): [v0]}
    res = run_table1(tmp_path / "t", runs, **kw)
    s = res["settings"]
    assert s["protocol"] == "paper" and s["world"] == "realistic" and s["start_cube"] == 3.0
    assert s["gust"] == {"force_n": 11.5, "z": [8.0, 10.0], "directions": ["+x", "-x", "+y", "-y"]}
    assert s["training"] == {"aero_model": "nominal", "start_cube": 1.0, "randomize": None}
    gusts = [f"vertical_gust{d}" for d in GUST_DIRECTIONS]
    want = {f"{c}/{g}" for c in ("mpc", "l1mpc") for g in ("horizontal", "vertical", *gusts)}
    want |= {f"acmlp/horizontal/{h0}"} | {f"acmlp/{g}/{v0}" for g in ("vertical", *gusts)}
    assert set(res["cells"]) == want and len(calls) == len(want)  # no acmpc run given: its cells left out
    for call in calls:  # what evaluate_controller was asked for
        assert call["aero"] == "realistic" and call["start_cube"] == 3.0 and call["episodes"] == 2
    forces = sorted(tuple(c["env_overrides"]["disturbances"][0].force) for c in calls if c["env_overrides"])
    assert forces == sorted(3 * [tuple(11.5 * x for x in d) for d in GUST_DIRECTIONS.values()])
    for key, c in res["cells"].items():  # what each cell was flown on (the summary's world) and records
        assert c["protocol"] == "paper" and c["aero_model"] == "realistic" and c["start_cube"] == 3.0, key
        assert f"/{c['setting']}" in key
        if c["gust"]:
            assert c["gust_force"] == [11.5 * x for x in GUST_DIRECTIONS[c["gust"]]]
            assert c["setting"] == f"vertical_gust{c['gust']}"
        else:
            assert c["setting"] in ("horizontal", "vertical")
        if key.startswith("acmlp"):
            assert c["train_aero_model"] == "nominal" and c["train_start_cube"] == 1.0 and c["seed"] == 0
            assert c["off_protocol"] == [] and c["samples"] == 40
    # resume: nothing flown again; a seed given later flies only its own cells
    calls.clear()
    run_table1(tmp_path / "t", runs, **kw)
    assert calls == []
    res = run_table1(tmp_path / "t", {**runs, ("acmlp", "horizontal"): [h0, h1]}, **kw)
    assert [(c["name"], c["run"]) for c in calls] == [("acmlp", h1)] and len(res["cells"]) == len(want) + 1
    sr = [100 * res["cells"][f"acmlp/horizontal/{r}"]["success_rate"] for r in (h0, h1)]
    row = next(line for line in res["markdown"].splitlines() if line.startswith("| Horizontal | AC-MLP |"))
    assert f"| {sr[0]:.2f} (s0) / {sr[1]:.2f} (s1) | {np.mean(sr):.2f} +- {np.std(sr, ddof=1):.2f} |" in row
    assert "| 74.78 | 7.74 |" in row
    note = res["markdown"].splitlines()[-1]
    assert "realistic world" in note and "3.0 m cube" in note and "2 starts" in note and "+x, -x, +y, -y" in note
    assert "AC-MLP horizontal 2" in note and "AC-MLP vertical 1" in note
    assert "| Vertical + gust, mean of +x, -x, +y, -y | MPC |  | 50.00 |  | 1.00 | 0 | 6.44 |" in res["markdown"]
    with pytest.raises(ConfigError, match="other settings"):
        run_table1(tmp_path / "t", {}, **{**kw, "protocol": "nominal"})


def _trained_as(run, folder, **config):
    """A copy of the run folder ``run`` whose checkpoint says it was trained with ``config`` (a run trained so,
    without the training)."""
    import shutil

    from acmpc.checkpoint import load_checkpoint, save_checkpoint

    shutil.copytree(run, folder)
    ckpt = load_checkpoint(folder)
    ckpt["config"] = {**ckpt["config"], **config}
    save_checkpoint(folder / "checkpoint.pt", ckpt)
    return str(folder)


def test_table1_paper_protocol_refuses_runs_trained_off_protocol(tmp_path, monkeypatch):
    """A learned run trained on the realistic world, from a 3 m cube, on another track or of another agent is
    refused by name (run, field, value) before anything is flown, through the CLI with exit 2; with
    --allow-off-protocol-runs it is flown and the table names it."""
    from click.testing import CliRunner

    import acmpc.studies.table1 as t1
    from cli import main

    tmp_path = tmp_path.resolve()  # (the cells name their runs resolved)
    ok = _tiny_run(tmp_path / "ok", track="horizontal")
    real = _trained_as(ok, tmp_path / "real", aero_model="realistic")
    cube = _trained_as(ok, tmp_path / "cube", start_cube=3.0)
    hover = _trained_as(ok, tmp_path / "hover", track="hover")
    calls = _spy_evaluations(monkeypatch, _fake_summary)
    monkeypatch.setattr(t1, "_references", lambda *a: {"horizontal": ("h.npz", 1.0), "vertical": ("v.npz", 1.0)})
    kw = {"episodes": 2, "only": ["acmlp"], "log": lambda *_: None}
    for run, what in ((real, "aero_model = 'realistic'"), (cube, "start_cube = 3.0"), (hover, "track = 'hover'")):
        with pytest.raises(ConfigError, match=what) as err:
            t1.run_table1(tmp_path / "t", {("acmlp", "horizontal"): [ok, run]}, **kw)
        assert run in str(err.value) and "checkpoint.pt" in str(err.value) and "--allow-off-protocol-runs" in str(
            err.value)
    with pytest.raises(ConfigError, match="agent is acmlp, not acmpc"):
        t1.run_table1(tmp_path / "t", {("acmpc", "horizontal"): [ok]}, **kw)
    assert calls == [] and not (tmp_path / "t").exists()
    res = CliRunner().invoke(main, ["study", "table1", "--out", str(tmp_path / "t"), "--episodes", "2", "--only",
                                    "acmlp", "--run", f"acmlp:horizontal={cube}"])
    assert res.exit_code == 2 and "start_cube = 3.0" in res.output and cube in res.output
    res = t1.run_table1(tmp_path / "t", {("acmlp", "horizontal"): [ok, cube]}, allow_off_protocol=True, **kw)
    assert len(calls) == 2 and res["cells"][f"acmlp/horizontal/{cube}"]["off_protocol"] == [["start_cube", 3.0, 1.0]]
    assert "Runs trained off the protocol (--allow-off-protocol-runs): cube: start_cube 3.0 (protocol 1.0)" in res[
        "markdown"]
    assert "Runs trained off" not in t1.run_table1(tmp_path / "t", {("acmlp", "horizontal"): [ok]}, **kw)["markdown"]


def test_table1_difference_interval_on_given_numbers():
    """Welch's t interval over seeds (checked against scipy's t-test and by hand), Newcombe's score interval over
    starts (his published example), and which one difference_interval takes."""
    import numpy as np
    from scipy import stats

    from acmpc.studies.table1 import difference_interval, newcombe_interval, welch_interval, wilson_interval

    a, b = [0.90, 0.85, 0.95], [0.70, 0.80, 0.74]
    d, lo, hi = welch_interval(a, b)
    ref = stats.ttest_ind(a, b, equal_var=False).confidence_interval(0.95)
    assert d == pytest.approx(0.9 - 0.7466666666666667) and (lo, hi) == pytest.approx((ref.low, ref.high))
    va, vb = np.var(a, ddof=1) / 3, np.var(b, ddof=1) / 3  # by hand: Welch-Satterthwaite df, t quantile
    df = (va + vb) ** 2 / (va**2 / 2 + vb**2 / 2)
    assert hi - d == pytest.approx(stats.t.ppf(0.975, df) * np.sqrt(va + vb))
    assert welch_interval([0.5, 0.5], [0.25, 0.25]) == (0.25, 0.25, 0.25)
    # Newcombe (1998), Stat. Med. 17: 56/70 - 48/80, method 10: 0.0524 to 0.3339; Wilson 0/10: 0 to 0.2775
    d, lo, hi = newcombe_interval(56, 70, 48, 80)
    assert (round(d, 4), round(lo, 4), round(hi, 4)) == (0.2, 0.0524, 0.3339)
    assert wilson_interval(0, 10)[0] == pytest.approx(0.0, abs=1e-12)
    assert round(wilson_interval(0, 10)[1], 4) == 0.2775
    two = difference_interval(a, b, [100] * 3, [100] * 3)
    assert two["method"] == "welch" and (two["lower"], two["upper"]) == pytest.approx((ref.low, ref.high))
    one = difference_interval([0.8], [0.6], [70], [80])  # one seed per agent: over the starts
    assert one["method"] == "wilson" and (one["lower"], one["upper"]) == newcombe_interval(56, 70, 48, 80)[1:]
    mixed = difference_interval([0.8], [0.6, 0.6], [70], [40, 40])
    assert mixed["method"] == "wilson" and mixed["difference"] == pytest.approx(0.2)


def test_table1_paper_table_shows_each_seed_its_mean_and_std_and_the_difference():
    """format_table1 on given numbers: each seed's value, mean +- sample std over seeds, the paper's beside, the
    AC-MPC - AC-MLP row with its Welch interval, the gust mean per seed, a note naming how it was flown."""
    import numpy as np

    from acmpc.studies.table1 import GUST_DIRECTIONS, format_table1, welch_interval

    dirs = list(GUST_DIRECTIONS)
    settings = {"protocol": "paper", "world": "realistic", "episodes": 100, "start_cube": 3.0, "thrust_margin": 0.8,
                "rate_margin": 0.8, "gate_tol": 0.05, "seed": 12345,
                "gust": {"force_n": 11.5, "z": [8.0, 10.0], "directions": dirs},
                "training": {"aero_model": "nominal", "start_cube": 1.0, "randomize": None}}
    sr = {"acmpc": [0.9, 0.8, 0.85], "acmlp": [0.7, 0.75, 0.6]}
    cells, runs = {}, {}
    for agent, rates in sr.items():
        runs[f"{agent}:horizontal"] = [f"/r/{agent}{i}" for i in range(3)]
        runs[f"{agent}:vertical"] = [f"/r/{agent}v{i}" for i in range(2)]
        for i, r in enumerate(rates):
            cells[f"{agent}/horizontal//r/{agent}{i}"] = {"success_rate": r, "mean_speed": 5.0 + i, "episodes": 100,
                                                          "seed": i, "run": f"/r/{agent}{i}"}
        for i in range(2):
            for k, d in enumerate(dirs):
                cells[f"{agent}/vertical_gust{d}//r/{agent}v{i}"] = {
                    "success_rate": 0.1 * k + 0.05 * i, "mean_speed": 1.0, "episodes": 100, "seed": i}
    md = format_table1({"settings": settings, "cells": cells, "runs": runs, "references": {}})
    lines = md.splitlines()
    row = next(line for line in lines if line.startswith("| Horizontal | AC-MPC |"))
    assert "| 90.00 (s0) / 80.00 (s1) / 85.00 (s2) | 85.00 +- 5.00 | 5.00 (s0) / 6.00 (s1) / 7.00 (s2) |" in row
    assert "| 6.00 +- 1.00 | 90.37 | 6.51 |" in row
    d, lo, hi = welch_interval(sr["acmpc"], sr["acmlp"])
    diff = next(line for line in lines if line.startswith("| Horizontal | **AC-MPC - AC-MLP**"))
    assert f"{100 * d:+.2f} [{100 * lo:+.2f}, {100 * hi:+.2f}] (Welch t, 3 vs 3 seeds)" in diff
    assert "| +15.59 |" in diff
    mean = next(line for line in lines if line.startswith("| Vertical + gust, mean of +x, -x, +y, -y | AC-MLP |"))
    per_seed = [np.mean([0.1 * k + 0.05 * i for k in range(4)]) for i in range(2)]
    assert f"{100 * per_seed[0]:.2f} (s0) / {100 * per_seed[1]:.2f} (s1)" in mean and "| 6.5 | 10.67 |" in mean
    assert next(line for line in lines if line.startswith("| Vertical | **AC-MPC")).count("| - |") == 1  # none flown
    assert "Welch t over the seeds' values" in lines[-1] and "realistic world" in lines[-1]


def test_table1_nominal_protocol_is_todays_study_and_resumes_its_result_folders(tmp_path, monkeypatch):
    """--protocol nominal: today's settings (no protocol key: the shipped docs/results_data/table1.json resumes
    without flying a cell) and today's table; the paper-only options are refused there."""
    from pathlib import Path

    from click.testing import CliRunner

    import acmpc.studies.table1 as t1
    from cli import main

    shipped = Path(__file__).resolve().parents[1] / "docs" / "results_data" / "table1.json"
    old = tmp_path / "runs" / "study_table1"  # the study's folder as it always was
    old.mkdir(parents=True)
    (old / "table1.json").write_text(shipped.read_text())
    calls = _spy_evaluations(monkeypatch, _fake_summary)
    monkeypatch.setattr(t1, "_references", lambda *a: {"horizontal": ("h.npz", 3.0), "vertical": ("v.npz", 4.0)})
    monkeypatch.chdir(tmp_path)
    out = CliRunner().invoke(main, ["study", "table1", "--protocol", "nominal", "--only", "mpc,l1mpc"])
    assert out.exit_code == 0, out.output
    res = json.loads((old / "table1.json").read_text())
    assert calls == [] and set(res["settings"]) == {"episodes", "start_cube", "thrust_margin", "rate_margin",
                                                   "gate_tol", "seed", "gust"}
    md = (old / "table1.md").read_text()
    assert md.startswith("| controller | Horizontal SR % | v m/s | Vertical SR % |") and md in out.output
    assert "| MPC (ours) | 73.91 | 9.25 | 71.31 |" in md and "nominal world" in md and "along world +x" in md
    with pytest.raises(ConfigError, match="other settings"):  # the paper protocol is another table
        t1.run_table1(old, {}, only=["mpc"], log=lambda *_: None)
    for args, msg in ((["--gust-directions", "+y"], "--gust-directions is a --protocol paper option"),
                      (["--allow-off-protocol-runs"], "--allow-off-protocol-runs is a --protocol paper option"),
                      (["--run", "acmlp:horizontal=a", "--run", "acmlp:horizontal=b"], "one --run per cell")):
        out = CliRunner().invoke(main, ["study", "table1", "--protocol", "nominal", *args])
        assert out.exit_code == 2 and msg in out.output, out.output
    out = CliRunner().invoke(main, ["study", "table1", "--gust-directions", "+z", "--out", str(tmp_path / "z")])
    assert out.exit_code == 2 and "gust direction '+z'" in out.output


def test_timing_tiny_schema_and_resume(tmp_path):
    from acmpc.studies.timing import run_timing

    kw = {"horizons": [2], "steps": 5, "train_horizons": [], "train_iterations": 1, "log": lambda *_: None}
    res = run_timing(tmp_path / "t", **kw)
    cells = res["cells"]
    assert {"inference/acmlp", "inference/acmpc/N2", "training/acmlp"} == set(cells)
    for k in ("inference/acmlp", "inference/acmpc/N2"):
        assert cells[k]["mean_ms"] > 0 and cells[k]["p99_ms"] >= cells[k]["mean_ms"] * 0.5
    assert cells["training/acmlp"]["samples_per_s"] > 0
    assert "| AC-MPC N = 2 | untrained [512, 512] |" in res["markdown"]
    again = run_timing(tmp_path / "t", **kw)
    assert again["cells"]["inference/acmlp"]["wall_s"] == cells["inference/acmlp"]["wall_s"]  # not re-measured


def test_timing_time_to_success_reads_the_first_iteration_at_the_level_per_seed(tmp_path):
    """From a saved learning-curve JSON: the first iteration whose training success reaches the level, its samples
    and cumulative wall time, per seed; a seed that never gets there says so; bad files and arms are named."""
    from click.testing import CliRunner

    from acmpc.config import TrainConfig
    from acmpc.studies.timing import time_to_success
    from cli import main

    def curve(success):
        n = len(success)
        return {"samples": [25_000 * (i + 1) for i in range(n)], "success_rate": success,
                "return": [0.0] * n, "std": [0.3] * n, "wall_s": [10.0 * (i + 1) for i in range(n)]}

    arms = {"mlp": {"change": {"agent": "acmlp"}, "spread": {}, "rows": [{"seed": 0}, {"seed": 1}],
                    "curves": [curve([0.0, 0.5, 0.95, 0.2]), curve([0.0, 0.1, 0.2, 0.3])]},
            "mpc": {"change": {"agent": "acmpc", "horizon": 5}, "spread": {}, "rows": [{"seed": 3}],
                    "curves": [curve([None, 0.9, 1.0, 1.0])]}}
    src = tmp_path / "cost.json"
    src.write_text(json.dumps({"study": "cost", "base": TrainConfig().to_dict(), "arms": arms}))
    r = time_to_success(src, "mlp")
    assert (r["agent"], r["horizon"], r["budget"]) == ("acmlp", None, 100_000)
    assert r["seeds"] == [{"seed": 0, "samples": 75_000, "wall_s": 30.0}, {"seed": 1, "samples": None, "wall_s": None}]
    assert time_to_success(src, "mlp", level=0.5)["seeds"][0]["samples"] == 50_000
    m = time_to_success(src, "mpc")
    assert (m["horizon"], m["seeds"][0]["wall_s"]) == (5, 20.0)
    with pytest.raises(ConfigError, match=r"no such arm \(it has mlp, mpc\)"):
        time_to_success(src, "nope")
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    with pytest.raises(ConfigError, match="bad.json: not a learning-curve study"):
        time_to_success(bad, "mlp")
    res = CliRunner().invoke(main, ["study", "timing", "--quick", "--out", str(tmp_path / "t"),
                                    "--curves", f"{src}:mlp", "--curves", f"{src}:mpc"])
    assert res.exit_code == 0, res.output
    md = (tmp_path / "t" / "timing.md").read_text()
    assert "| AC-MLP | circle | mlp (cost.json) | 0 / 1 | 0.5 / never | 0.07 M / never | 21 min |" in md
    assert "| AC-MPC N = 5 | circle | mpc (cost.json) | 3 | 0.3 | 0.05 M | 22h06 |" in md
    assert len(json.loads((tmp_path / "t" / "timing.json").read_text())["time_to_success"]) == 2
    res = CliRunner().invoke(main, ["study", "timing", "--quick", "--out", str(tmp_path / "t"), "--curves", "x"])
    assert res.exit_code != 0 and "STUDY_JSON:ARM" in res.output


def _tiny_run(folder, seed=0, iterations=1, resume=False, **kw):
    from acmpc.config import TrainConfig
    from acmpc.ppo import Trainer

    cfg = TrainConfig(**{"track": "hover", "agent": "acmlp", "drones": 4, "n_steps": 10, "iterations": iterations,
                         "hidden": [16, 16], "minibatch_size": 40, "epochs": 1, "seed": seed, **kw})
    Trainer(cfg, folder, resume=resume, quiet=True).train(progress=False)
    return str(folder)


def test_parameters_tiny_sweep_applies_each_parameter(tmp_path):
    import numpy as np

    from acmpc.studies.parameters import overrides_for, run_parameters
    from quadrace.drone import load_drone
    from quadrace.env import EnvConfig, QuadRaceVectorEnv

    run = _tiny_run(tmp_path / "run")
    sweeps = {"mass": [1.0, 1.27], "inertia_xy": [0.2], "rate_limits": [0.6]}
    res = run_parameters(tmp_path / "p", {"acmlp": run}, episodes=2, sweeps=sweeps, log=lambda *_: None)
    assert {(c["param"], c["scale"]) for c in res["cells"].values()} == {
        ("mass", 1.0), ("mass", 1.27), ("inertia_xy", 0.2), ("rate_limits", 0.6)}
    assert all(0 <= c["success_rate"] <= 1 and c["samples"] == 40 for c in res["cells"].values())
    assert len(res["png"]) == 3 and "| acmlp | run | " in res["markdown"]
    # the overrides reach the plant: mass and x/y inertia scaled, rate commands clipped
    drone = load_drone("4s")
    env = QuadRaceVectorEnv("hover", 2, config=EnvConfig(**overrides_for("inertia_xy", 0.2, drone),
                                                         **overrides_for("mass", 1.27, drone)), seed=0)
    env.reset(seed=0)
    ids = env.sim.world.body_ids
    np.testing.assert_allclose(env.sim.m.body_inertia[ids], np.tile(drone.inertia * np.array([0.2, 0.2, 1.0]), (2, 1)))
    np.testing.assert_allclose(env.sim.m.body_mass[ids], 1.27 * drone.mass)
    env = QuadRaceVectorEnv("hover", 1, config=EnvConfig(**overrides_for("rate_limits", 0.6, drone)), seed=0)
    np.testing.assert_allclose(env.action_high[1:], 0.6 * drone.rate_limits)
    with pytest.raises(ConfigError, match="no such run folder"):
        run_parameters(tmp_path / "q", {"acmpc": str(tmp_path / "nope")}, episodes=2, log=lambda *_: None)


def test_parameters_several_seeds_per_agent_add_only_their_cells_and_remeasure_a_run_trained_on(tmp_path):
    """A second seed given later flies only its own cells; the table shows the mean and each run's value; a run
    trained further since is measured again; the same folder twice is refused."""
    from acmpc.studies.parameters import run_parameters

    a, b = _tiny_run(tmp_path / "a", seed=0), _tiny_run(tmp_path / "b", seed=1)
    kw = {"episodes": 2, "sweeps": {"mass": [1.0, 1.27]}, "log": lambda *_: None}
    one = run_parameters(tmp_path / "p", {"acmlp": [a]}, **kw)
    walls = {k: c["wall_s"] for k, c in one["cells"].items()}
    two = run_parameters(tmp_path / "p", {"acmlp": [a, b]}, **kw)
    assert len(two["cells"]) == 4 and {k: two["cells"][k]["wall_s"] for k in walls} == walls  # a's not re-flown
    assert {c["seed"] for c in two["cells"].values()} == {0, 1}
    row = next(line for line in two["markdown"].splitlines() if line.startswith("| acmlp |"))
    assert "| a, b |" in row and row.count(" / ") == 2  # mean (run a / run b) at both points
    _tiny_run(tmp_path / "b", seed=1, iterations=2, resume=True)  # b resumes and trains on: its cells are stale
    three = run_parameters(tmp_path / "p", {"acmlp": [a, b]}, **kw)
    assert {c["samples"] for c in three["cells"].values() if c["label"] == "b"} == {80}
    assert {k: three["cells"][k]["wall_s"] for k in walls} == walls
    with pytest.raises(ConfigError, match="the same run folder twice"):
        run_parameters(tmp_path / "p", {"acmlp": [a, str(tmp_path / "a" / ".")]}, **kw)


def test_laptimes_tiny_schema_and_mean_rows_over_seeds(tmp_path):
    from acmpc.studies.laptimes import run_laptimes

    a, b = _tiny_run(tmp_path / "a", seed=0), _tiny_run(tmp_path / "b", seed=1)
    res = run_laptimes(tmp_path / "l", {"acmlp": a}, episodes=2, reference_lap=False, log=lambda *_: None)
    assert {(c["agent"], c["model"], c["label"]) for c in res["cells"].values()} == {
        ("acmlp", "nominal", "a"), ("acmlp", "realistic", "a")}
    assert "| acmlp | a | hover | realistic |" in res["markdown"] and "5.179 s" in res["markdown"]
    assert "mean of" not in res["markdown"]
    res = run_laptimes(tmp_path / "l", {"acmlp": [a, b]}, episodes=2, reference_lap=False, log=lambda *_: None)
    assert len(res["cells"]) == 4
    assert "| **acmlp, mean of 2 runs** | | hover | nominal |" in res["markdown"]
    with pytest.raises(ConfigError, match="other settings"):
        run_laptimes(tmp_path / "l", {"acmlp": a}, episodes=3, reference_lap=False, log=lambda *_: None)


@pytest.mark.parametrize("name, args, files", [
    ("timing", [], ["timing.json", "timing.md"]),
    ("parameters", ["--run", "acmlp=RUN"], ["parameters.json", "parameters.md"]),
    ("laptimes", ["--run", "acmlp=RUN"], ["laptimes.json", "laptimes.md"]),
    ("table1", ["--only", "mpc"], ["table1.json", "table1.md"]),
])
def test_every_evaluation_study_has_a_quick_form_on_the_command_line(tmp_path, monkeypatch, name, args, files):
    """`quadrace study NAME --quick`: a seconds-scale run that writes the study's files, in its own --out folder
    by default (not over the full study's)."""
    from click.testing import CliRunner

    from cli import main

    if name == "table1":
        pytest.importorskip("casadi")
    run = _tiny_run(tmp_path / "run")
    monkeypatch.chdir(tmp_path)
    res = CliRunner().invoke(main, ["study", name, "--quick", *[a.replace("RUN", run) for a in args]])
    assert res.exit_code == 0, res.output
    folder = "table1_paper" if name == "table1" else name  # (table1's default protocol: the paper's)
    out = tmp_path / "runs" / f"study_{folder}_quick"
    for f in files:
        assert (out / f).is_file(), f
    data = json.loads((out / files[0]).read_text())
    assert data["cells"] and not (tmp_path / "runs" / f"study_{folder}").exists()
    settings = data["settings"]
    assert settings["steps"] == 5 if name == "timing" else settings["episodes"] == 2
    if name == "parameters":
        assert {c["scale"] for c in data["cells"].values() if c["param"] == "mass"} == {1.0, 1.36}


def test_hessian_features_of_a_quadratic_critic_are_its_known_hessian():
    """V(o) = 0.5 o'Ao + b'o: the features are J'AJ exactly (float64 HVPs), for any J."""
    import numpy as np
    import torch

    from acmpc.studies.hessian import features, value_hessians

    rng = np.random.default_rng(0)
    d, n = 7, 5
    M = rng.standard_normal((d, d))
    A = M + M.T
    b = rng.standard_normal(d)

    class Quadratic(torch.nn.Module):
        def forward(self, o):
            At, bt = torch.as_tensor(A, dtype=o.dtype), torch.as_tensor(b, dtype=o.dtype)
            return (0.5 * (o @ At) * o).sum(-1) + o @ bt

    obs = rng.standard_normal((n, d))
    J = rng.standard_normal((n, d, 6))
    H = value_hessians(Quadratic(), obs, J, batch=2)
    np.testing.assert_allclose(H, np.einsum("nok,op,npl->nkl", J, A, J), rtol=1e-10, atol=1e-10)
    assert features(H).shape == (n, 21)


def test_hessian_probe_finds_a_planted_link_and_none_in_noise():
    """The ridge probe with episode-grouped CV: y linear in X -> held-out R^2 ~ 1; y independent of X -> ~ 0;
    the split never cuts an episode."""
    import numpy as np

    from acmpc.studies.hessian import episode_split, probe, shuffled_null

    rng = np.random.default_rng(1)
    n, groups = 3000, np.repeat(np.arange(60), 50)
    X = rng.standard_normal((n, 21))
    y_link = X @ rng.standard_normal((21, 6)) + 0.05 * rng.standard_normal((n, 6))
    y_noise = rng.standard_normal((n, 6))
    test = episode_split(groups, seed=0)
    assert 0.1 < test.mean() < 0.3
    assert all(len(set(test[groups == g])) == 1 for g in np.unique(groups))
    good = probe(X, y_link, groups, test, boot=50)
    bad = probe(X, y_noise, groups, test, boot=50)
    assert good["r2_mean"] > 0.99 and good["ci95"][0] > 0.98
    assert bad["r2_mean"] < 0.05
    null = shuffled_null(X, y_link, groups, test, n=5, seed=0)
    assert max(null) < 0.2  # i.i.d. rows: moving labels between episodes destroys the link


def test_hessian_study_quick_schema_and_resume(tmp_path, monkeypatch):
    import acmpc.studies.hessian as hessian_study
    from acmpc.config import TrainConfig
    from acmpc.ppo import Trainer
    from acmpc.studies.hessian import run_hessian

    run = tmp_path / "run"
    cfg = TrainConfig(track="circle", agent="acmpc", drones=4, n_steps=10, iterations=1, hidden=[16, 16],
                      minibatch_size=40, epochs=1)
    Trainer(cfg, run, quiet=True).train(progress=False)
    kw = dict(samples=256, drones=8, random_critics=1, shuffles=3, boot=10, log=lambda *_: None)
    res = run_hessian(tmp_path / "h", {"acmpc": str(run)}, **kw)
    assert {"trained", "untrained_0", "random_features", "state_only", "shuffled"} <= set(res["cells"])
    assert len(res["cells"]["trained"]["features"]["r2"]) == 6 and 0 <= res["cells"]["shuffled"]["p_value"] <= 1
    assert res["data"]["used"] + res["data"]["excluded_near_gates"] == 256
    assert "| Hessian of the trained critic |" in res["markdown"] and (tmp_path / "h" / "hessian.md").exists()
    def no_recompute(*a, **k):
        raise AssertionError("a finished probe was recomputed")

    monkeypatch.setattr(hessian_study, "value_hessians", no_recompute)
    again = run_hessian(tmp_path / "h", {"acmpc": str(run)}, **kw)  # resumed: no Hessian is computed again
    assert again["cells"]["trained"] == res["cells"]["trained"]
    with pytest.raises(ConfigError, match="needs --run acmpc"):
        run_hessian(tmp_path / "x", {"acmlp": str(run)}, **kw)
    monkeypatch.undo()
    for norm in (False, True):  # C4: an AC-MLP critic on the same states, which must mean the same to it
        mlp = tmp_path / f"mlp{norm}"
        Trainer(TrainConfig(track="circle", agent="acmlp", drones=4, n_steps=10, iterations=1, hidden=[16, 16],
                            minibatch_size=40, epochs=1, normalize_obs=norm), mlp, quiet=True).train(progress=False)
        if norm:
            with pytest.raises(ConfigError, match="needs both runs on raw observations"):
                run_hessian(tmp_path / "h5", {"acmpc": str(run), "acmlp": str(mlp)}, **kw)
        else:
            c4 = run_hessian(tmp_path / "h4", {"acmpc": str(run), "acmlp": str(mlp)}, **kw)
            assert len(c4["cells"]["acmlp_critic"]["features"]["r2"]) == 6
            assert "C4: Hessian of the AC-MLP critic" in c4["markdown"]


@pytest.mark.parametrize("name", ["cost", "mpve", "exploration"])
def test_learning_curve_studies_quick_schema_and_resume(tmp_path, name, monkeypatch):
    """`quadrace study cost|mpve|exploration --quick`: every arm trains and evaluates, the table / JSON / PNG are
    written, and a second call reuses the finished runs instead of training again."""
    import json

    import acmpc.seeds
    from acmpc.config import TrainConfig
    from acmpc.studies.curves import STUDIES, run_curves

    only = list(STUDIES[name])[:2]
    res = run_curves(name, tmp_path / name, TrainConfig(), [0], quick=True, only=only, log=lambda *_: None)
    assert list(res["arms"]) == only
    for arm in only:
        a = res["arms"][arm]
        assert len(a["rows"]) == 1 and len(a["curves"][0]["samples"]) == 2
        assert 0.0 <= a["spread"]["eval_success_rate"]["mean"] <= 1.0
        assert all(v > 0 for v in a["curves"][0]["std"])  # the policy std per iteration, from the metrics
        if "init_log_std" in a["change"]:  # the arm's initial std reached the policy (2 Adam steps later)
            assert abs(math.log(a["curves"][0]["std"][0]) - a["change"]["init_log_std"]) < 0.01
        saved = TrainConfig.from_yaml(tmp_path / name / arm / "s0" / "config.yaml")  # what the run trained with
        for k, v in a["change"].items():
            assert getattr(saved, k) == v
    data = json.loads((tmp_path / name / f"{name}.json").read_text())
    assert data["study"] == name and (tmp_path / name / f"{name}.png").exists()
    assert f"| {only[0]} |" in res["markdown"]
    means, per_seed = res["markdown"].split("Per seed")
    for table, pipes in ((means, 10), (per_seed, 9)):  # header + one row per arm, every row complete
        rows = [ln for ln in table.splitlines() if ln.startswith("| ") and "---" not in ln]
        assert len(rows) == 1 + len(only) and all(ln.count("|") == pipes for ln in rows), rows

    def no_training(*a, **k):
        raise AssertionError("a finished run was trained again")

    monkeypatch.setattr(acmpc.seeds, "Trainer", no_training, raising=False)
    monkeypatch.setattr("acmpc.ppo.Trainer", no_training)
    again = run_curves(name, tmp_path / name, TrainConfig(), [0], quick=True, only=only, log=lambda *_: None)
    assert again["arms"][only[0]]["rows"] == res["arms"][only[0]]["rows"]
    with pytest.raises(ConfigError, match="arms are"):
        run_curves(name, tmp_path / "x", TrainConfig(), [0], quick=True, only=["nope"], log=lambda *_: None)
    other = next(n for n in STUDIES if n != name)  # another study's --out is refused before anything trains
    with pytest.raises(ConfigError, match=f"holds a {name} study .*give the {other} study another --out"):
        run_curves(other, tmp_path / name, TrainConfig(), [0], quick=True, log=lambda *_: None)
    from acmpc.studies.cells import open_study

    with pytest.raises(ConfigError, match=f"holds a {name} study"):
        open_study(tmp_path / name, "laptimes", {})


def test_the_per_seed_table_keeps_each_seed_and_reads_half_the_budget():
    """Two seeds, one that flies and one that never does: each cell lists both in seed order, and the training
    success at half the budget is the last iteration at or below it (not the next one)."""
    from acmpc.studies.curves import format_seed_table

    rows = [{"seed": 0, "samples": 4e6, "eval_success_rate": 1.0, "eval_lap_time": 3.061, "eval_gates_passed": 8.0,
             "samples_to_train_success_0.9": 1.82e6},
            {"seed": 1, "samples": 4e6, "eval_success_rate": 0.0, "eval_lap_time": None, "eval_gates_passed": 5.0,
             "samples_to_train_success_0.9": None}]
    curves = [{"samples": [1e6, 2e6, 3e6, 4e6], "success_rate": [0.1, 0.75, 0.9, 0.95], "std": [0.3, 0.2],
               "wall_s": [60.0, 1896.0]},
              {"samples": [1e6, 2.5e6, 4e6], "success_rate": [0.0, 0.5, 0.6], "std": [0.3, 0.16], "wall_s": [3726.0]}]
    res = {"seeds": [0, 1], "arms": {"cholesky": {"rows": rows, "curves": curves}}}
    lines = format_seed_table(res)
    assert lines[0] == "Per seed (each cell: the arm's seeds in order, s0 / s1):"
    assert lines[-1] == ("| cholesky | 100 / 0 | 3.06 / - | 8.0 / 5.0 | 1.82 M / never | 0.75 / 0.00 | 0.200 / 0.160 "
                         "| 31.6 / 62.1 |")


def test_a_studys_arms_share_one_pool_of_jobs(tmp_path):
    """--jobs 2 over two arms of one seed each: both train at once (one pool for the study, not one per arm), and
    each arm still gets its own seeds.json."""
    import json

    from acmpc.config import TrainConfig
    from acmpc.studies.curves import run_curves

    res = run_curves("cost", tmp_path, TrainConfig(), [0], jobs=2, quick=True, only=["diag", "full"],
                     log=lambda *_: None)
    assert [a["rows"][0]["run"] for a in res["arms"].values()] == [str(tmp_path / a / "s0") for a in ("diag", "full")]
    for arm in ("diag", "full"):
        assert json.loads((tmp_path / arm / "seeds.json").read_text())["seeds"] == [0]
        saved = TrainConfig.from_yaml(tmp_path / arm / "s0" / "config.yaml")
        assert saved.cost == arm and saved.threads == 1


def test_an_arm_equal_to_another_studys_arm_is_copied_not_trained(tmp_path, monkeypatch):
    """The cost study's diag arm is the MPVE study's no-MPVE lambda 0.95 arm: `--reuse` copies its runs in."""
    from acmpc.config import TrainConfig
    from acmpc.studies.curves import run_curves

    quiet = dict(quick=True, log=lambda *_: None)
    run_curves("cost", tmp_path / "cost", TrainConfig(), [0], only=["diag"], **quiet)

    def no_training(*a, **k):
        raise AssertionError("a run that exists elsewhere was trained again")

    monkeypatch.setattr("acmpc.ppo.Trainer", no_training)
    res = run_curves("mpve", tmp_path / "mpve", TrainConfig(), [0], only=["no_mpve_lambda0.95"],
                     reuse=[tmp_path / "cost"], **quiet)
    row = res["arms"]["no_mpve_lambda0.95"]["rows"][0]
    assert row["copied_from"] == str((tmp_path / "cost" / "diag" / "s0").resolve())
    assert "Runs copied from other studies (same config and seed): no_mpve_lambda0.95 s0 <- " in res["markdown"]
    with pytest.raises(AssertionError, match="trained again"):  # an arm with another config is not matched
        run_curves("mpve", tmp_path / "mpve", TrainConfig(), [0], only=["mpve_lambda0.95"],
                   reuse=[tmp_path / "cost"], **quiet)


def test_run_options_repeat_per_agent_only_where_a_study_takes_seeds():
    from quadrace_cli.studies import _agent_run_lists, _agent_runs

    assert _agent_run_lists(("acmpc=a", "acmlp=m", "acmpc=b")) == {"acmpc": ["a", "b"], "acmlp": ["m"]}
    assert _agent_runs(("acmpc=a", "acmlp=m")) == {"acmpc": "a", "acmlp": "m"}
    with pytest.raises(ConfigError, match="one run per agent"):
        _agent_runs(("acmpc=a", "acmpc=b"))
    with pytest.raises(ConfigError, match="AGENT=RUN"):
        _agent_run_lists(("runs/a",))


def test_from_json_rebuilds_a_study_from_saved_arms_of_the_same_config(tmp_path, monkeypatch):
    """`--from-json`: the MPVE study's no-MPVE lambda 0.95 arm is found in a cost study's JSON (its diag arm, the
    same config) and tabled without training; an arm no source holds is refused, naming how the nearest differs;
    a file that is no study's JSON is refused by name."""
    import json

    from acmpc.config import TrainConfig
    from acmpc.studies.curves import run_curves

    cost = run_curves("cost", tmp_path / "cost", TrainConfig(), [0], quick=True, only=["diag"], log=lambda *_: None)

    def no_training(*a, **k):
        raise AssertionError("--from-json trained")

    monkeypatch.setattr("acmpc.ppo.Trainer", no_training)
    src = tmp_path / "cost" / "cost.json"
    res = run_curves("mpve", tmp_path / "mpve", TrainConfig(), [0], quick=True, only=["no_mpve_lambda0.95"],
                     from_json=[src], log=lambda *_: None)
    arm = res["arms"]["no_mpve_lambda0.95"]
    assert arm["rows"] == cost["arms"]["diag"]["rows"] and arm["from_json_arm"] == "diag"
    assert "no_mpve_lambda0.95 <- " in res["markdown"] and (tmp_path / "mpve" / "mpve.png").exists()
    assert json.loads((tmp_path / "mpve" / "mpve.json").read_text())["arms"]["no_mpve_lambda0.95"]["change"] == {
        "agent": "acmpc", "mpve": False, "gae_lambda": 0.95}
    with pytest.raises(ConfigError, match=r"mpve_lambda0.5 \(nearest: .*'diag', which differs in .*gae_lambda"):
        run_curves("mpve", tmp_path / "mpve", TrainConfig(), [0], quick=True, only=["mpve_lambda0.5"],
                   from_json=[src], log=lambda *_: None)
    with pytest.raises(ConfigError, match=r"seeds \[0\] \(want \[0, 1\]\)"):
        run_curves("mpve", tmp_path / "mpve", TrainConfig(), [0, 1], quick=True, only=["no_mpve_lambda0.95"],
                   from_json=[src], log=lambda *_: None)
    bad = tmp_path / "bad.json"
    bad.write_text('{"study": "cost"}')
    with pytest.raises(ConfigError, match="bad.json: not a study's JSON"):
        run_curves("mpve", tmp_path / "mpve", TrainConfig(), [0], quick=True, from_json=[bad], log=lambda *_: None)
    saved = json.loads(src.read_text())
    del saved["arms"]["diag"]["curves"]
    bad.write_text(json.dumps(saved))
    with pytest.raises(ConfigError, match="bad.json: not a study's JSON .*arm 'diag' has no curves"):
        run_curves("mpve", tmp_path / "mpve", TrainConfig(), [0], quick=True, from_json=[bad], log=lambda *_: None)
