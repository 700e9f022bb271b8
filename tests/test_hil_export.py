"""Policy export format (hil.export): write, load, refuse bad files; runner observation; bench."""

import json
import zipfile

import numpy as np
import pytest
import torch

from hil.bench import bench_policy
from hil.export import SCHEMA_VERSION, load_policy, read_manifest, track_to_dict, write_policy
from hil.runtime import PolicyRunner
from hil.state import VehicleState
from quadrace import ConfigError
from quadrace.drone import load_drone
from quadrace.track import load_track, track_from_dict

DRONE = load_drone("4s")
TRACK = load_track("circle")


class Tiny(torch.nn.Module):
    def __init__(self, obs_dim=36):
        super().__init__()
        torch.manual_seed(0)
        self.net = torch.nn.Linear(obs_dim + 13, 4)

    def forward(self, obs, x0):
        return torch.tanh(self.net(torch.cat([obs, x0], dim=-1)))


def _export(path, module=None, **kw):
    args = dict(task="racing", obs_dim=36, nx=13, drone=DRONE, track=TRACK,
                action_low=np.array([0.0, -10, -10, -4]), action_high=np.array([45.2, 10, 10, 4]),
                action_centre=np.array([9.81, 0, 0, 0]),
                obs_norm={"mean": [0.0] * 36, "var": [4.0] * 36, "clip": 10.0, "eps": 1e-8})
    args.update(kw)
    return write_policy(path, module or Tiny(), **args)


def test_roundtrip_matches_eager_module(tmp_path):
    mod = Tiny()
    path = _export(tmp_path / "p.pt", mod)
    pol = load_policy(path, expect_drone=DRONE)
    assert pol.manifest["schema"] == SCHEMA_VERSION and pol.track.num_gates == 8
    obs, x0 = np.random.default_rng(0).normal(size=36), np.r_[np.zeros(3), 1, 0, 0, 0, np.zeros(6)]
    with torch.no_grad():
        a_n = mod(torch.tensor(obs / 2.0, dtype=torch.float32)[None], torch.tensor(x0, dtype=torch.float32)[None])
    np.testing.assert_allclose(pol.act(obs, x0), pol.action.to_physical(a_n.numpy()[0]), atol=1e-5)


def test_track_survives_the_manifest():
    back = track_from_dict(track_to_dict(TRACK))
    np.testing.assert_allclose(back.gate_pos, TRACK.gate_pos)
    np.testing.assert_allclose(back.gate_rot, TRACK.gate_rot, atol=1e-9)
    np.testing.assert_allclose(back.start_pos, TRACK.start_pos)


def test_refuses_missing_corrupt_wrong_schema_other_drone(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_policy(tmp_path / "nope.pt")
    (tmp_path / "junk.pt").write_bytes(b"\x00garbage" * 100)
    with pytest.raises(ConfigError, match="corrupt or not a policy export"):
        load_policy(tmp_path / "junk.pt")
    good = _export(tmp_path / "p.pt")
    cut = tmp_path / "cut.pt"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(ConfigError, match="corrupt"):
        load_policy(cut)
    with pytest.raises(ConfigError, match="differ"):
        load_policy(good, expect_drone=DRONE.replace(mass=1.0))
    # rewrite the manifest with another schema
    old = tmp_path / "old.pt"
    with zipfile.ZipFile(good) as zin, zipfile.ZipFile(old, "w") as zout:
        for item in zin.infolist():
            data = zin.read(item)
            if item.filename.endswith("quadrace_policy.json"):
                data = json.dumps({**json.loads(data), "schema": 99}).encode()
            zout.writestr(item, data)
    with pytest.raises(ConfigError, match="schema 99 is not supported"):
        read_manifest(old)
    plain = tmp_path / "plain.pt"
    torch.jit.save(torch.jit.script(Tiny()), str(plain))
    with pytest.raises(ConfigError, match="not a quadrace policy export"):
        load_policy(plain)


def test_untraceable_policy_is_refused(tmp_path):
    class Branchy(Tiny):
        def forward(self, obs, x0):
            out = super().forward(obs, x0)
            return out if float(obs.sum()) > 0 else -out  # data-dependent: tracing freezes one branch

    with pytest.raises(ConfigError, match="does not reproduce"):
        _export(tmp_path / "b.pt", Branchy())


def test_runner_builds_racing_observation_and_bench(tmp_path):
    path = _export(tmp_path / "p.pt")
    runner = PolicyRunner(str(path), DRONE, TRACK)
    s = VehicleState(t=0, p=TRACK.start_pos.copy(), q=np.array([1.0, 0, 0, 0]), v=np.zeros(3))
    a = runner.act(s)
    assert a.shape == (4,) and np.all(np.isfinite(a))
    with pytest.raises(ConfigError, match="task"):
        PolicyRunner(str(path), DRONE, load_track("hover"))
    r = bench_policy(str(path), steps=50)
    assert 0 < r["mean_ms"] <= r["p99_ms"]  # no timing bound: `quadrace bench policy` reports the numbers
