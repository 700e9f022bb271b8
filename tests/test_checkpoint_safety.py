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
