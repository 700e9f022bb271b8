"""Bad input: clear errors naming the file/field/value, and a non-zero exit from the CLI."""

import json
from pathlib import Path

import pytest
import yaml
from click.testing import CliRunner

from cli import main
from quadrace import ConfigError
from quadrace.drone import load_drone
from quadrace.env import QuadRaceVectorEnv
from quadrace.track import load_track

GOOD_TRACK = {
    "name": "t",
    "gates": [{"pos": [2, 0, 2], "yaw_deg": 0}, {"pos": [6, 0, 2], "yaw_deg": 0}],
    "start": {"pos": [0, 0, 2]},
    "world_box": {"min": [-5, -5, 0], "max": [10, 5, 5]},
}


def write(tmp_path, name, data):
    p = tmp_path / name
    p.write_text(data if isinstance(data, str) else yaml.safe_dump(data))
    return p


def test_good_user_track_file_loads(tmp_path):
    t = load_track(write(tmp_path, "t.yaml", GOOD_TRACK))
    assert t.num_gates == 2


@pytest.mark.parametrize(
    "mutate,needle",
    [
        (lambda d: d["gates"][0].update(quat=[0, 0, 0, 0]) or d["gates"][0].pop("yaw_deg"), "zero norm"),
        (lambda d: d["gates"][1].update(pos=[2.5, 0.3, 2]), "overlap"),
        (lambda d: d["gates"][0].update(pos=[1, 2]), r"gates\[0\]\.pos"),
        (lambda d: d.update(laps=0), "laps"),
        (lambda d: d.update(world_box={"min": [0, 0, 0], "max": [-1, 5, 5]}), "world_box"),
        (lambda d: d.update(colour="red"), "unknown field 'colour'"),
        (lambda d: d["gates"][1].update(pos=[60, 0, 2]), "outside world_box"),
        (lambda d: d.update(gates=[]), "at least one gate"),
    ],
)
def test_bad_track_fields_name_the_problem(tmp_path, mutate, needle):
    data = json.loads(json.dumps(GOOD_TRACK))
    mutate(data)
    path = write(tmp_path, "bad.yaml", data)
    with pytest.raises(ConfigError, match=needle) as exc:
        load_track(path)
    assert str(path) in str(exc.value)


def test_unknown_track_and_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="unknown track 'nowhere'"):
        load_track("nowhere")
    with pytest.raises(ConfigError, match="not found"):
        load_track(tmp_path / "missing.yaml")


def test_malformed_yaml(tmp_path):
    with pytest.raises(ConfigError, match="malformed YAML"):
        load_track(write(tmp_path, "m.yaml", "gates: [ {pos: [1, 2, 3]\n"))


def test_negative_mass_and_unknown_drone_field(tmp_path):
    with pytest.raises(ConfigError, match=r"'mass': must be in \[0.01, 100\] kg, got -0\.5"):
        load_drone(write(tmp_path, "d.yaml", {"mass": -0.5}))
    with pytest.raises(ConfigError, match="unknown field 'mas'"):
        load_drone(write(tmp_path, "d2.yaml", {"mas": 1.0}))
    with pytest.raises(ConfigError, match="cannot lift"):
        load_drone(write(tmp_path, "d3.yaml", {"mass": 5.0}))


def test_unknown_aero_model():
    with pytest.raises(ConfigError, match="unknown aero model 'wind'"):
        QuadRaceVectorEnv("hover", 1, "wind")


@pytest.mark.parametrize(
    "args,needle",
    [
        (["track", "show", "nowhere"], "unknown track"),
        (["bench", "env", "--model", "wind", "--drones", "2", "--seconds", "0.1"], "unknown aero model"),
        (["bench", "env", "--track", "/nonexistent/t.yaml", "--drones", "2", "--seconds", "0.1"], "not found"),
        (["train", "--agent", "dqn"], "Invalid value for '--agent'"),
        (["train", "--cost", "tri"], "Invalid value for '--cost'"),
        (["train", "--mpc-model", "bicycle"], "Invalid value for '--mpc-model'"),
        (["train", "--horizon", "1"], "horizon"),
        (["train", "--track", "nowhere", "--iterations", "1"], "unknown track"),
        (["train", "--resume", "/nonexistent/run"], "run folder not found"),
        (["eval", "/nonexistent/run"], "no checkpoint"),
        (["train", "--config", "/nonexistent/c.yaml"], "config file not found"),
        (["train", "--config", "/nowhere/circle_quick.yaml"], "ships with quadrace: pass 'circle_quick'"),
        (["train", "--config", "circle_quik"], "unknown config 'circle_quik' (built-in: circle_curriculum"),
        (["study", "cost", "--config", "nope", "--quick"], "unknown config 'nope'"),
    ],
)
def test_cli_exits_nonzero_with_message(args, needle):
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 2
    assert needle in res.output


def test_cli_track_show_and_bench_json(tmp_path, monkeypatch):
    out = tmp_path / "t.png"
    res = CliRunner().invoke(main, ["track", "show", "splits", "--out", str(out)])
    assert res.exit_code == 0 and out.stat().st_size > 10_000
    assert res.output.startswith(f"wrote {out} (7 gates")  # the path written, printed as given
    res = CliRunner().invoke(main, ["bench", "env", "--drones", "4", "--seconds", "0.2", "--json"])
    assert res.exit_code == 0
    row = json.loads(res.output)
    assert {"ctrl_steps_per_s", "physics_steps_per_s", "drones", "model", "ratio_to_mujoco"} <= set(row)
    assert row["drones"] == 4 and row["ctrl_steps_per_s"] > 0 and row["mujoco_alone_world_steps_per_s"] > 0
    assert row["ratio_to_mujoco"] == pytest.approx(row["world_steps_per_s"] / row["mujoco_alone_world_steps_per_s"])
    from quadrace import substep

    monkeypatch.setattr(substep, "core", substep.core)  # --numpy-step switches it off for the process
    res = CliRunner().invoke(main, ["bench", "env", "--drones", "2", "--seconds", "0.1", "--numpy-step", "--json"])
    assert res.exit_code == 0 and json.loads(res.output)["substep"] == "numpy"


def test_a_built_in_config_by_name_is_the_checkout_file():
    from acmpc.config import CONFIGS_DIR, TrainConfig

    root = Path(__file__).resolve().parents[1]
    assert TrainConfig.from_yaml("circle_quick") == TrainConfig.from_yaml(root / "configs" / "circle_quick.yaml")
    assert TrainConfig.from_yaml("ablation/f_new_default") == TrainConfig.from_yaml(CONFIGS_DIR / "ablation" /
                                                                                     "f_new_default.yaml")


@pytest.mark.parametrize("field,value", [("drones", 10**9), ("n_steps", 10**9), ("hidden", [65536, 65536]),
                                         ("threads", 100000), ("seed", 2**70), ("hidden", [8] * 40)])
def test_a_size_no_machine_can_hold_is_refused_naming_the_field(field, value):
    from acmpc.config import TrainConfig

    with pytest.raises(ConfigError, match=field):
        TrainConfig.from_dict({field: value}, "c.yaml")


@pytest.mark.parametrize("argv,needle", [(["bench", "env", "--seconds", "nan"], "--seconds"),
                                         (["bench", "env", "--seconds", "inf"], "--seconds"),
                                         (["eval", "runs/x", "--seed", "-1"], "--seed"),
                                         (["bench", "policy", "circle_acmlp_transfer", "--steps", "0"], "--steps"),
                                         (["eval", "--policy", "circle_acmlp_transfer", "--pos-drift", "nan"],
                                          "--pos-drift"),
                                         (["fly-check", "--px4-build", "x", "--out", "y", "--ending-at", "nan"],
                                          "--ending-at")])
def test_cli_numbers_out_of_range_are_refused_before_anything_runs(argv, needle):
    from click.testing import CliRunner

    from cli import main

    r = CliRunner().invoke(main, argv)
    assert r.exit_code == 2 and needle in r.output


def test_a_udp_port_beyond_65535_is_a_clear_error():
    from hil.mavlink_io import MavLink

    with pytest.raises(ConfigError, match="port 99999 is outside 0-65535"):
        MavLink("udpin://127.0.0.1:99999")


@pytest.mark.parametrize("argv,needle", [
    (["train", "--out", "{file}"], "is an existing file; it must name a folder"),
    (["train", "--out", "{file}/run"], "is a file, not a folder"),
    (["eval", "runs/x", "--controller", "mpc", "--out", "{file}"], "is an existing file; it must name a folder"),
    (["study", "table1", "--out", "{file}"], "is an existing file"),
    (["export", "runs/x", "--out", "{dir}"], "is a folder; it must name a file, e.g. {dir}/policy.qpol"),
    (["replay", "runs/x", "--out", "{dir}"], "is a folder; it must name a file"),
    (["eval", "runs/x", "--video", "{dir}"], "is a folder; it must name a file"),
    (["track", "show", "circle", "--out", "{dir}"], "is a folder; it must name a file"),
    (["plan", "circle", "--out", "{file}/ref.npz"], "is a file, not a folder"),
])
def test_an_out_path_of_the_wrong_kind_is_refused_before_anything_runs(tmp_path, argv, needle):
    (tmp_path / "f.txt").write_text("keep")
    names = {"file": str(tmp_path / "f.txt"), "dir": str(tmp_path)}
    r = CliRunner().invoke(main, [a.format(**names) for a in argv])
    assert r.exit_code == 2 and needle.format(**names) in r.output, r.output
    assert (tmp_path / "f.txt").read_text() == "keep" and sorted(p.name for p in tmp_path.iterdir()) == ["f.txt"]


BIG = 10**60  # a 60-digit integer: any field refuses it by name (no OverflowError from a float conversion)


@pytest.mark.parametrize("kind,text,needle", [
    ("track", f"name: t\ngates:\n- pos: [2, 0, {BIG}]\n- pos: [6, 0, 2]\nstart: {{pos: [0, 0, 2]}}\n",
     "field 'gates[0].pos[2]' is an integer of 61 digits"),
    ("track", f"name: t\ngates:\n- pos: [2, 0, 2]\n  size: {BIG}\n- pos: [6, 0, 2]\nstart: {{pos: [0, 0, 2]}}\n",
     "field 'gates[0].size' is an integer of 61 digits"),
    ("config", f"horizon: {BIG}\n", "field 'horizon' is an integer of 61 digits"),
    ("drone", f"mass: {BIG}\n", "field 'mass' is an integer of 61 digits"),
    ("profile", f"name: p\nmass_scale: [0.9, {BIG}]\n", "field 'mass_scale[1]' is an integer of 61 digits"),
])
def test_a_60_digit_integer_in_a_yaml_file_is_refused_naming_the_field(tmp_path, kind, text, needle):
    from acmpc.config import TrainConfig
    from quadrace.randomization import load_profile

    path = write(tmp_path, f"{kind}.yaml", text)
    load = {"track": lambda: load_track(str(path)), "config": lambda: TrainConfig.from_yaml(path),
            "drone": lambda: load_drone(str(path)), "profile": lambda: load_profile(str(path), load_drone("4s"))}
    with pytest.raises(ConfigError, match=str(path)) as err:
        load[kind]()
    assert needle in str(err.value)


@pytest.mark.parametrize("data,needle", [
    ({"lr": 10**400}, "'lr' must be a finite number"), ({"horizon": BIG}, "'horizon': must be <= 1,000"),
    ({"mpc_max_iter": BIG}, "'mpc_max_iter'"), ({"iterations": BIG}, "'iterations'"),
    ({"total_samples": BIG}, "'total_samples'"), ({"start_cube": BIG}, "'start_cube': must be <= 1000"),
])
def test_huge_numbers_given_to_a_config_by_code_are_refused_naming_the_field(data, needle):
    from acmpc.config import TrainConfig

    with pytest.raises(ConfigError, match=needle):
        TrainConfig.from_dict(data, "c.yaml")


def test_huge_numbers_in_a_track_given_by_code_are_refused():
    from quadrace.track import track_from_dict

    for mutate in (lambda t: t["gates"][0].update(yaw_deg=10**400), lambda t: t.update(time_limit=BIG)):
        track = json.loads(json.dumps(GOOD_TRACK))
        mutate(track)
        with pytest.raises(ConfigError, match="must be a finite number within"):
            track_from_dict(track, "t.yaml")


@pytest.mark.parametrize("argv,needle", [
    (["train", "--horizon", str(BIG)], "'horizon'"), (["train", "--seeds", f"{BIG},1"], "--seeds values"),
    (["train", "--hidden", f"{BIG},4"], "--hidden"), (["eval", "runs/x", "--episodes", str(BIG)], "--episodes"),
    (["bench", "mpc", "--horizons", str(BIG)], "--horizons values must be in [2, 1000]"),
    (["bench", "mpc", "--batches", str(BIG)], "--batches"), (["study", "timing", "--horizons", str(BIG)], "--horizons"),
    (["bench", "train", "--drones", str(BIG)], "--drones"), (["plan", "circle", "--nodes", str(BIG)], "--nodes"),
    (["eval", "--policy", "circle_acmlp_transfer", "--start-cube", str(BIG)], "--start-cube"),
])
def test_a_60_digit_cli_number_is_refused_naming_the_option(argv, needle):
    r = CliRunner().invoke(main, argv)
    assert r.exit_code == 2 and needle in r.output, r.output
