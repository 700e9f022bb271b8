"""Shipped policies (assets/policies/): flown by name, unknown names listed, every shipped file loads, passes the
export checks and flies one step in the world."""

import numpy as np
import pytest

import hil.shipped as shipped_mod
from hil.policy_runner import PolicyRunner
from hil.shipped import resolve, shipped
from hil.state import VehicleState
from quadrace import ConfigError
from quadrace.drone import load_drone
from quadrace.track import load_track


def test_names_resolve_and_unknown_names_list_the_shipped_ones(tmp_path, monkeypatch):
    from acmpc.config import TrainConfig
    from acmpc.ppo import Trainer
    from hil.export import export_run

    cfg = TrainConfig(track="hover", agent="acmlp", drones=4, n_steps=8, iterations=1, hidden=[16, 16],
                      minibatch_size=32, epochs=1, eval_episodes=0)
    Trainer(cfg, tmp_path / "run", quiet=True).train(progress=False)
    (tmp_path / "policies").mkdir()
    export_run(tmp_path / "run", tmp_path / "policies" / "tiny_hover.qpol")
    monkeypatch.setattr(shipped_mod, "POLICY_DIR", tmp_path / "policies")
    assert list(shipped()) == ["tiny_hover"]
    assert resolve("tiny_hover") == str(tmp_path / "policies" / "tiny_hover.qpol")
    assert resolve("builtin:gates") == "builtin:gates"
    with pytest.raises(ConfigError, match="shipped: tiny_hover"):
        resolve("circle_race")
    runner = PolicyRunner("tiny_hover", load_drone("4s"), load_track("hover"))  # flown by name
    a = runner.act(VehicleState(t=0.0, p=np.array([0.0, 0.0, 5.0]), q=np.array([1.0, 0, 0, 0]), v=np.zeros(3),
                                omega=np.zeros(3)))
    assert a.shape == (4,) and np.all(np.isfinite(a))


@pytest.mark.parametrize("name", sorted(shipped()) or ["<none shipped>"])
def test_every_shipped_policy_loads_and_flies_one_step(name):
    if name == "<none shipped>":
        pytest.skip("no policy in assets/policies/")
    from hil.export import load_policy
    from hil.shipped import card

    info = card(name)
    pol = load_policy(shipped()[name], expect_drone=load_drone(info.get("drone", "4s")))  # the export checks
    track = load_track(info["track"])
    runner = PolicyRunner(name, load_drone(info.get("drone", "4s")), track)
    p0 = track.start_pos if hasattr(track, "start_pos") else np.array([0.0, 0.0, 2.0])
    a = runner.act(VehicleState(t=0.0, p=np.asarray(p0, float), q=np.array([1.0, 0, 0, 0]), v=np.zeros(3),
                                omega=np.zeros(3)))
    assert pol is not None and a.shape == (4,) and np.all(np.isfinite(a))
    assert {"run", "trained_on", "eval"} <= set(info)


@pytest.mark.parametrize("name", sorted(shipped()) or ["<none shipped>"])
def test_every_shipped_policy_flies_its_lap_in_our_world_through_the_flight_runtime(name):
    """The shipped file, through hil.PolicyRunner (what PX4 flights run), closed loop in the world its card says
    it flies at 100 %: one deterministic episode finishes its lap near the card's lap time."""
    if name == "<none shipped>":
        pytest.skip("no policy in assets/policies/")
    from hil.policy_rollout import fly_policy_in_world
    from hil.shipped import card

    cells = {c["cell"]: c for c in card(name)["eval"]["cells"]}
    model = "realistic" if cells.get("realistic", {}).get("success_rate") == 1.0 else "nominal"
    (rep,), track = fly_policy_in_world(name, model=model, episodes=1)
    assert track == card(name)["track"] and rep.crash is None and rep.lap_time is not None
    assert rep.lap_time == pytest.approx(cells[model]["lap_time_mean"], rel=0.05)
    # the gate counter of the last step: the lap's last gate (counting from 0) or past it
    assert np.all(np.isfinite(rep.p)) and rep.gate[-1] >= len(load_track(track).gate_pos) - 1


def test_replay_of_an_unknown_policy_name_lists_the_shipped_ones():
    from click.testing import CliRunner

    from cli import main

    r = CliRunner().invoke(main, ["replay", "no_such_policy", "--out", "x.gif"])
    assert r.exit_code == 2 and "shipped:" in r.output


def test_eval_policy_flies_the_export_batched_as_its_run_evaluated(tmp_path):
    """`quadrace eval --policy FILE`: the export, stepped batched over the harness's drones (ExportedPolicy
    .step_batch, per-drone warm starts), gives the run's own deterministic eval on the same starts."""
    from click.testing import CliRunner

    from acmpc.config import TrainConfig
    from acmpc.evaluate import evaluate_controller
    from acmpc.ppo import Trainer
    from cli import main
    from hil.export import export_run

    cfg = TrainConfig(track="hover", agent="acmpc", drones=4, n_steps=8, iterations=1, hidden=[16, 16],
                      minibatch_size=32, epochs=1, eval_episodes=0)
    Trainer(cfg, tmp_path / "run", quiet=True).train(progress=False)
    export_run(tmp_path / "run", tmp_path / "p.qpol")
    kw = {"episodes": 6, "chunk": 3, "aero": "nominal", "plots": False}
    ours = evaluate_controller("acmpc", run=tmp_path / "run", **kw)
    r = CliRunner().invoke(main, ["eval", "--policy", str(tmp_path / "p.qpol"), "--episodes", "6", "--chunk", "3",
                                  "--model", "nominal", "--json"])
    assert r.exit_code == 0, r.output
    import json

    theirs = json.loads(r.output.strip().splitlines()[-1])
    assert theirs["controller"] == "export" and theirs["episodes"] == 6
    for key in ("success_rate", "gates_passed_mean", "crashes", "mpc_failures"):
        assert theirs[key] == ours[key], key
    assert theirs["mean_speed"] == pytest.approx(ours["mean_speed"], rel=1e-4)
    text = CliRunner().invoke(main, ["eval", "--policy", str(tmp_path / "p.qpol"), "--episodes", "2", "--model",
                                     "nominal"])
    assert text.exit_code == 0 and f"eval of {tmp_path / 'p.qpol'} (export) on 'hover'" in text.output, text.output
    bad = CliRunner().invoke(main, ["eval", str(tmp_path / "run"), "--policy", str(tmp_path / "p.qpol")])
    assert bad.exit_code == 2 and "--policy flies an export" in bad.output
