"""One schema per file kind and per CLI value: types, ranges, cross-field checks, size limits; fuzzed loaders."""

import json
import re
import time

import pytest
import yaml
from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from acmpc.config import TrainConfig
from cli import main
from quadrace import ConfigError
from quadrace.drone import drone_from_dict, load_drone
from quadrace.track import load_track, track_from_dict
from quadrace.yaml_files import loads

TRACK = {"name": "t", "gates": [{"pos": [2, 0, 2], "yaw_deg": 0}, {"pos": [6, 0, 2], "yaw_deg": 0}],
         "start": {"pos": [0, 0, 2]}, "world_box": {"min": [-5, -5, 0], "max": [10, 5, 5]}}


def _track(**changes):
    d = json.loads(json.dumps(TRACK))
    d.update(changes)
    return d


def test_yaml_alias_bomb_is_refused_at_once(tmp_path):
    bomb = "a: &a [x, x, x, x, x, x, x, x, x]\n" + "".join(
        f"{c}: &{c} [{', '.join(['*' + p] * 9)}]\n" for p, c in zip("abcdefgh", "bcdefghi", strict=True))
    path = tmp_path / "bomb.yaml"
    path.write_text(bomb)
    assert len(bomb) < 600
    t0 = time.perf_counter()
    with pytest.raises(ConfigError, match="aliases"):
        load_track(path)
    assert time.perf_counter() - t0 < 1.0


def test_yaml_12_floats_and_file_kinds(tmp_path):
    assert loads("a: 1e0\nb: 3e-4\nc: -2.5E+3\nd: 1_000\ne: x1e3") == {"a": 1.0, "b": 3e-4, "c": -2500.0,
                                                                        "d": 1000, "e": "x1e3"}
    (tmp_path / "dir.yaml").mkdir()
    with pytest.raises(ConfigError, match="not a regular file"):
        load_track(tmp_path / "dir.yaml")
    (tmp_path / "latin.yaml").write_bytes(b"name: caf\xe9\n")
    with pytest.raises(ConfigError, match="not UTF-8"):
        load_track(tmp_path / "latin.yaml")
    (tmp_path / "big.yaml").write_text("#" * 1_000_001)
    with pytest.raises(ConfigError, match="more than"):
        load_track(tmp_path / "big.yaml")


@pytest.mark.parametrize("changes,needle", [
    ({"name": "../../.."}, "field 'name'"),
    ({"name": "a/b"}, "field 'name'"),
    ({"name": ".hidden"}, "field 'name'"),
    ({"laps": 10**20}, "field 'laps'"),
    ({"start": {"pos": [0, 0, 0]}}, "start.pos"),
    ({"start": {"pos": [1e300, 0, 2]}}, "beyond"),
    ({"task": "hover", "gates": [], "target": [0, 0, 7]}, "target"),
    ({"time_limit": 1e9}, "time_limit"),
])
def test_track_cross_field_and_range_checks(changes, needle):
    with pytest.raises(ConfigError, match=needle):
        track_from_dict(_track(**changes), "t.yaml")


@pytest.mark.parametrize("changes,field,allowed", [
    ({"world_box": {"min": [-5, -5, -1], "max": [10, 5, 5]}}, "world_box.min", "[0, 10000] m"),
    ({"time_limit": 1e-9}, "time_limit", "[0.1, 3600] s"),
    ({"time_limit": 0}, "time_limit", "[0.1, 3600] s"),
    ({"gates": [{"pos": [2, 0, 2], "size": 1e-300}]}, "gates[0].size", "[0.1, 100] m"),
    ({"gates": [{"pos": [2, 0, 2], "bar": 1e-300}]}, "gates[0].bar", "[0.01, 10] m"),
    ({"gates": [{"pos": [2, 0, 2], "size": 1e6}]}, "gates[0].size", "[0.1, 100] m"),
    ({"laps": 10**6}, "laps", "[1, 1000]"),
])
def test_physically_absurd_track_values_are_refused_with_the_range(tmp_path, changes, field, allowed):
    path = tmp_path / "t.yaml"
    path.write_text(yaml.safe_dump(_track(**changes)))
    with pytest.raises(ConfigError, match=re.escape(field)) as exc:
        load_track(path)
    assert str(path) in str(exc.value) and allowed in str(exc.value)


def test_a_60_digit_integer_in_a_track_file_names_the_field(tmp_path):
    path = tmp_path / "t.yaml"
    path.write_text(yaml.safe_dump(_track()).replace("time_limit", "x") + f"time_limit: {10**59}\n")
    with pytest.raises(ConfigError, match=r"field 'time_limit' is an integer of 60 digits") as exc:
        load_track(path)
    assert str(path) in str(exc.value)


@pytest.mark.parametrize("changes,field,allowed", [
    ({"mass": 1e-9}, "mass", "[0.01, 100] kg"),
    ({"mass": -0.5}, "mass", "[0.01, 100] kg"),
    ({"inertia": [1e-12, 1e-12, 1e-12]}, "inertia", "[1e-06, 10] kg m^2"),
    ({"thrust_max": 1e12}, "thrust_max", "[0.01, 1000] N"),
    ({"motor_tau": 1e-9}, "motor_tau", "[0.001, 1] s"),
    ({"rate_gain": [1e6, 20, 10]}, "rate_gain", "[0.1, 200] 1/s"),
    ({"gravity": 1e-9}, "gravity", "[1, 30] m/s^2"),
    ({"rotor_positions": [[1e3, 0, 0], [0, 1, 0], [1, 0, 0], [0, -1, 0]]}, "rotor_positions", "[-2, 2] m"),
    ({"aero": {"latency": 5.0}}, "'aero.latency'", "[0, 0.1] s"),
    ({"aero": {"air_density": 1e-9}}, "'aero.air_density'", "[0.01, 5] kg/m^3"),
    ({"mass": 0.01, "thrust_max": 900.0}, "thrust_max", "50 x the weight"),
])
def test_physically_absurd_drones_are_refused_with_the_range(tmp_path, changes, field, allowed):
    path = tmp_path / "d.yaml"
    path.write_text(yaml.safe_dump(changes))
    with pytest.raises(ConfigError, match=re.escape(field)) as exc:
        load_drone(path)
    assert str(path) in str(exc.value) and allowed in str(exc.value)


def test_every_shipped_track_drone_and_policy_is_within_the_ranges():
    from hil.export import load_policy  # a manifest's drone and track go through the same loaders
    from quadrace import ASSETS_DIR
    from quadrace.track import builtin_tracks

    assert all(load_track(t) for t in builtin_tracks())
    assert all(load_drone(p) for p in sorted((ASSETS_DIR / "drones").glob("*.yaml")))
    assert all(load_policy(p) for p in sorted((ASSETS_DIR / "policies").glob("*.qpol")))


def test_bad_track_and_drone_exit_2_from_the_cli(tmp_path):
    (tmp_path / "t.yaml").write_text(yaml.safe_dump(_track(time_limit=1e-9)))
    (tmp_path / "d.yaml").write_text(yaml.safe_dump({"mass": 1e-9}))
    for args, needle in ((["track", "show", str(tmp_path / "t.yaml")], "time_limit"),
                         (["aero", "--drone", str(tmp_path / "d.yaml")], "mass")):
        r = CliRunner().invoke(main, args)
        assert r.exit_code == 2 and needle in r.output, r.output


def test_many_gates_are_checked_fast_and_capped():
    d = _track(gates=[{"pos": [2.0 * i - 4000, 0, 2]} for i in range(1000)],
               world_box={"min": [-5000, -5, 0], "max": [5000, 5, 5]})
    t0 = time.perf_counter()
    assert track_from_dict(d, "t.yaml").num_gates == 1000
    assert time.perf_counter() - t0 < 2.0
    with pytest.raises(ConfigError, match="at most 1000"):
        track_from_dict({**d, "gates": d["gates"] + d["gates"][:1]}, "t.yaml")


@pytest.mark.parametrize("field,value,needle", [
    ("lr", "3e-4", "must be a number"), ("hidden", "512", "list of integers"), ("epochs", True, "an integer"),
    ("normalize_obs", "no", "true or false"), ("checkpoint_every", 0, ">= 1"), ("lr", float("nan"), "finite"),
    ("hidden", [0], "layer sizes"), ("seed", -1, ">= 0"), ("mpve_weight", -1.0, ">= 0"), ("threads", -2, ">= 0"),
])
def test_train_config_types_and_ranges(tmp_path, field, value, needle):
    with pytest.raises(ConfigError, match=needle) as exc:
        TrainConfig.from_dict({field: value}, source="c.yaml")
    assert "c.yaml" in str(exc.value) and field in str(exc.value)


@pytest.mark.parametrize("args,needle", [
    (["--seed", "-1"], "'seed'"), (["--threads", "-1"], "'threads'"), (["--hidden", "0"], "'hidden'"),
    (["--samples", "-100"], "'total_samples'"), (["--mpve-weight", "-1"], "'mpve_weight'"),
    (["--eval-episodes", "-1"], "'eval_episodes'"),
])
def test_train_cli_values_fail_before_training(tmp_path, args, needle):
    r = CliRunner().invoke(main, ["train", "--track", "hover", "--out", str(tmp_path / "r"), *args])
    assert r.exit_code == 2 and needle in r.output, r.output
    assert not (tmp_path / "r").exists()  # nothing written


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
                    lambda c: st.lists(c, max_size=4) | st.dictionaries(
                        st.sampled_from(["name", "gates", "pos", "start", "world_box", "min", "max", "laps",
                                         "task", "target", "yaw_deg", "quat", "size", "time_limit"]), c,
                        max_size=5), max_leaves=20))
def test_fuzz_track_loader_only_raises_config_errors(data):
    try:
        track_from_dict(data, "fuzz.yaml")
    except ConfigError:
        pass


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.dictionaries(st.sampled_from(["lr", "hidden", "epochs", "seed", "agent", "horizon", "gamma", "threads",
                                        "normalize_obs", "init_log_std", "iterations", "track", "cost"]),
                       st.none() | st.booleans() | st.integers(-5, 10**6) | st.floats() | st.text(max_size=6)
                       | st.lists(st.integers(-2, 600), max_size=3), max_size=4))
def test_fuzz_config_loader_only_raises_config_errors(data):
    try:
        TrainConfig.from_dict(data, "fuzz.yaml")
    except ConfigError:
        pass


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=300))
def test_fuzz_yaml_text_only_raises_config_errors(text):
    try:
        loads(text, "fuzz.yaml")
    except ConfigError:
        pass


def test_deeply_nested_yaml_is_a_config_error_not_a_recursion_error(tmp_path):
    path = tmp_path / "t.yaml"
    path.write_text("gates: " + "[" * 5000 + "]" * 5000 + "\n")
    with pytest.raises(ConfigError, match="nested too deeply"):
        load_track(path)


def test_yaml_safe_dump_of_a_track_round_trips():
    assert yaml.safe_dump(TRACK) and track_from_dict(loads(yaml.safe_dump(TRACK)), "t").num_gates == 2



@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.dictionaries(st.sampled_from(sorted(load_drone("4s").to_dict())),
                       st.none() | st.booleans() | st.integers(-10, 10**6) | st.floats() | st.text(max_size=5)
                       | st.lists(st.floats(), max_size=5) | st.lists(st.integers(-3, 3), max_size=12), max_size=4))
def test_fuzz_drone_loader_only_raises_config_errors(changes):
    base = load_drone("4s").to_dict()
    try:
        drone_from_dict({**base, **changes}, "fuzz.yaml")
    except ConfigError:
        pass
