"""Checkpoints are data: crafted pickles do not run, tampering is detected, numpy state round-trips exactly."""

import io
import json
import os
import pickle

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from acmpc.checkpoint import (
    append_jsonl,
    from_plain,
    load_checkpoint,
    save_checkpoint,
    to_plain,
    upgrade_checkpoint,
)
from cli import main
from quadrace import ConfigError


def _payload():
    rng = np.random.default_rng(3)
    return {"config": {"track": "hover"}, "obs": rng.normal(size=(4, 3)).astype(np.float32),
            "env_state": {"qpos": rng.normal(size=(2, 7)), "steps": np.arange(5, dtype=np.int64),
                          "mask": np.array([True, False]), "big": np.array([2**63 + 5], dtype=np.uint64),
                          "scalar": np.float64(1.5), "rng": rng.bit_generator.state, "empty": np.zeros((0, 3))},
            "agent": {"w": torch.randn(3, 3)}, "torch_rng": torch.get_rng_state(), "best": float("nan")}


def test_numpy_state_roundtrips_exactly(tmp_path):
    p = _payload()
    save_checkpoint(tmp_path / "checkpoint.pt", p)
    back = load_checkpoint(tmp_path)
    for key in ("qpos", "steps", "mask", "big", "empty"):
        a, b = p["env_state"][key], back["env_state"][key]
        assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)
        assert b.flags.writeable
    assert back["env_state"]["rng"] == p["env_state"]["rng"]
    assert back["env_state"]["scalar"] == 1.5 and np.isnan(back["best"])
    assert torch.equal(back["agent"]["w"], p["agent"]["w"])
    assert from_plain(to_plain([np.int32(4), (np.ones(2),)]))[0] == 4


class Evil:
    def __reduce__(self):
        return (os.system, ("touch EVIL_RAN",))


def test_a_crafted_pickle_is_refused_and_runs_nothing(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    torch.save({"schema": 2, "config": {}, "x": Evil()}, tmp_path / "checkpoint.pt")
    with pytest.raises(ConfigError, match="refusing to load"):
        load_checkpoint(tmp_path)
    assert not (tmp_path / "EVIL_RAN").exists()
    # the same inside a valid-looking outer envelope with a correct digest
    buf = io.BytesIO()
    torch.save({"config": {}, "x": Evil()}, buf)
    import hashlib
    inner = buf.getvalue()
    torch.save({"schema": 2, "sha256": hashlib.sha256(inner).hexdigest(),
                "payload": torch.frombuffer(bytearray(inner), dtype=torch.uint8)},
               tmp_path / "checkpoint.pt")
    with pytest.raises(ConfigError, match="corrupt checkpoint payload"):
        load_checkpoint(tmp_path)
    assert not (tmp_path / "EVIL_RAN").exists()


def test_flipped_bytes_in_the_weights_are_detected(tmp_path):
    save_checkpoint(tmp_path / "checkpoint.pt", _payload())
    outer = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    data = outer["payload"].clone()
    mid = len(data) // 2
    data[mid:mid + 64] ^= 0xFF
    torch.save({**outer, "payload": data}, tmp_path / "checkpoint.pt")
    with pytest.raises(ConfigError, match="checksum mismatch"):
        load_checkpoint(tmp_path)
    (tmp_path / "checkpoint.pt").write_bytes(b"PK\x03\x04 torn")
    with pytest.raises(ConfigError, match="corrupt"):
        load_checkpoint(tmp_path)


def test_schema_1_is_refused_with_the_upgrade_command_and_upgrades_only_when_trusted(tmp_path):
    old = {"schema": 1, "config": {"track": "hover"}, "obs": np.ones((2, 2))}
    with open(tmp_path / "checkpoint.pt", "wb") as f:
        torch.save(old, f, pickle_protocol=pickle.HIGHEST_PROTOCOL)
    with pytest.raises(ConfigError, match="quadrace checkpoint upgrade"):
        load_checkpoint(tmp_path)
    with pytest.raises(ConfigError, match="--trust"):
        upgrade_checkpoint(tmp_path, trust=False)
    r = CliRunner().invoke(main, ["checkpoint", "upgrade", str(tmp_path), "--trust"])
    assert r.exit_code == 0, r.output
    assert np.array_equal(load_checkpoint(tmp_path)["obs"], np.ones((2, 2)))
    assert (tmp_path / "checkpoint.pt.v1").exists()


def test_metrics_lines_are_strict_json(tmp_path):
    append_jsonl(tmp_path / "m.jsonl", {"a": float("nan"), "b": [float("inf"), 1.0], "c": 2})
    line = (tmp_path / "m.jsonl").read_text().strip()
    assert "NaN" not in line and "Infinity" not in line
    assert json.loads(line) == {"a": None, "b": [None, 1.0], "c": 2}


# ---------------------------------------------------------------- contents: wrong keys, types, shapes, NaN weights
@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    from tiny_configs import tiny_cfg

    from acmpc.ppo import Trainer

    run = tmp_path_factory.mktemp("ck") / "run"
    Trainer(tiny_cfg(iterations=1), run, quiet=True).train(progress=False)
    return run, load_checkpoint(run)


def _variant(trained, tmp_path, mutate):
    import copy
    import shutil

    run, ckpt = trained
    dst = tmp_path / "run"
    shutil.copytree(run, dst)
    save_checkpoint(dst / "checkpoint.pt", mutate(copy.deepcopy(ckpt)))
    return dst


def _nan_first(agent):
    name = next(k for k, v in agent.items() if v.ndim == 2)
    return {**agent, name: torch.full_like(agent[name], float("nan"))}


POLICY_FAULTS = [
    (lambda c: {k: v for k, v in c.items() if k != "agent"}, "key 'agent' is missing"),
    (lambda c: {**c, "agent": [1]}, "key 'agent' must be a mapping"),
    (lambda c: {**c, "agent": {k: "x" for k in c["agent"]}}, "must be a tensor"),
    (lambda c: {**c, "agent": dict(list(c["agent"].items())[1:])}, "is missing"),
    (lambda c: {**c, "agent": {k: torch.zeros(7) for k in c["agent"]}}, "must be a Tensor of shape"),
    (lambda c: {**c, "agent": _nan_first(c["agent"])}, "holds NaN/inf weights"),
    (lambda c: {k: v for k, v in c.items() if k != "normalizer"}, "key 'normalizer' is missing"),
    (lambda c: {**c, "normalizer": "x"}, "key 'normalizer' must be a mapping"),
    (lambda c: {**c, "normalizer": {**c["normalizer"], "mean": np.zeros(3), "var": np.ones(3)}},
     "must have the observation size"),
    (lambda c: {**c, "normalizer": {**c["normalizer"], "var": c["normalizer"]["var"] * np.nan}},
     "'normalizer.var' holds NaN/inf"),
    (lambda c: {**c, "config": [1]}, "key 'config' must be a mapping"),
]


@pytest.mark.parametrize("mutate,needle", POLICY_FAULTS)
def test_eval_export_and_resume_refuse_bad_checkpoint_contents_naming_the_key(trained, tmp_path, mutate, needle):
    from tiny_configs import tiny_cfg

    from acmpc.build import load_run
    from acmpc.ppo import Trainer

    run = _variant(trained, tmp_path, mutate)
    for load in (lambda: load_run(run), lambda: Trainer(tiny_cfg(iterations=2), run, resume=True, quiet=True)):
        with pytest.raises(ConfigError, match="checkpoint.pt: checkpoint key") as err:
            load()
        assert needle in str(err.value)


RESUME_FAULTS = [
    (lambda c: {**c, "iteration": -5}, "'iteration' must be a non-negative integer, got -5"),
    (lambda c: {**c, "iteration": "x"}, "'iteration' must be a non-negative integer"),
    (lambda c: {k: v for k, v in c.items() if k != "iteration"}, "'iteration' is missing"),
    (lambda c: {**c, "samples": 1.5}, "'samples' must be a non-negative integer"),
    (lambda c: {**c, "mpc_failures": "x"}, "'mpc_failures'"),
    (lambda c: {k: v for k, v in c.items() if k != "optimizer"}, "'optimizer' is missing"),
    (lambda c: {**c, "optimizer": {"state": 1}}, "'optimizer' must be an optimizer state"),
    (lambda c: {**c, "env_state": "x"}, "'env_state' must be a mapping"),
    (lambda c: {**c, "env_state": {**c["env_state"], "qpos": np.zeros(3)}}, "'env_state.qpos' must have shape"),
    (lambda c: {**c, "env_state": {k: v for k, v in c["env_state"].items() if k != "qvel"}},
     "'env_state.qvel' is missing"),
    (lambda c: {**c, "obs": np.zeros(3)}, "'obs' must have shape"),
    (lambda c: {**c, "torch_rng": torch.zeros(3)}, "'torch_rng' must be a Tensor"),
    (lambda c: {**c, "world_size": 2}, "'other_ranks' must be a list of 1"),
]


@pytest.mark.parametrize("mutate,needle", RESUME_FAULTS)
def test_resume_refuses_bad_training_state_naming_the_key(trained, tmp_path, mutate, needle):
    from tiny_configs import tiny_cfg

    from acmpc.ppo import Trainer

    run = _variant(trained, tmp_path, mutate)
    with pytest.raises(ConfigError, match="checkpoint.pt: checkpoint key") as err:
        Trainer(tiny_cfg(iterations=2), run, resume=True, quiet=True)
    assert needle in str(err.value)


def test_cli_refuses_nan_weights_and_a_truncated_checkpoint_with_exit_2(trained, tmp_path):
    run = _variant(trained, tmp_path, lambda c: {**c, "agent": _nan_first(c["agent"])})
    for argv in (["eval", str(run), "--episodes", "2"], ["export", str(run), "--out", str(tmp_path / "p.qpol")],
                 ["train", "--resume", str(run), "--iterations", "2"]):
        r = CliRunner().invoke(main, argv)
        assert isinstance(r.exception, SystemExit), (argv, r.exception)  # no traceback
        assert r.exit_code == 2 and "holds NaN/inf weights" in r.output, (argv, r.output)
    data = (run / "checkpoint.pt").read_bytes()
    (run / "checkpoint.pt").write_bytes(data[: len(data) // 2])
    r = CliRunner().invoke(main, ["eval", str(run), "--episodes", "2"])
    assert r.exit_code == 2 and "corrupt or truncated" in r.output
