"""Policy export format (hil.export): write, load, refuse bad files; runner observation; bench."""

import io
import zipfile

import numpy as np
import pytest
import torch

from acmpc.policy import MLPActor
from hil.bench import bench_policy
from hil.export import SCHEMA_VERSION, load_policy, network_spec, read_manifest, track_to_dict, write_policy
from hil.runtime import PolicyRunner
from hil.state import VehicleState
from hil.testing import rewrite_policy_file as rewrite
from quadrace import ConfigError
from quadrace.drone import load_drone
from quadrace.track import load_track, track_from_dict

DRONE = load_drone("4s")
TRACK = load_track("circle")


def tiny(obs_dim=36):
    torch.manual_seed(0)
    actor = MLPActor(obs_dim, [8], "tanh")
    with torch.no_grad():
        actor.net[-1].weight.normal_()  # visible outputs (the init's 0.01 gain gives ~hover)
    return actor


def _export(path, module=None, **kw):
    module = module or tiny()
    args = dict(task="racing", obs_dim=36, nx=13, drone=DRONE, track=TRACK,
                action_low=np.array([0.0, -10, -10, -4]), action_high=np.array([DRONE.accel_max, 10, 10, 4]),
                action_centre=np.array([9.81, 0, 0, 0]),
                obs_norm={"mean": [0.0] * 36, "var": [4.0] * 36, "clip": 10.0, "eps": 1e-8})
    args.update(kw)
    return write_policy(path, network_spec(module), module.state_dict(), **args)


def test_roundtrip_matches_eager_module(tmp_path):
    mod = tiny()
    path = _export(tmp_path / "p.pt", mod)
    pol = load_policy(path, expect_drone=DRONE)
    assert pol.manifest["schema"] == SCHEMA_VERSION and pol.track.num_gates == 8
    obs, x0 = np.random.default_rng(0).normal(size=36), np.r_[np.zeros(3), 1, 0, 0, 0, np.zeros(6)]
    with torch.no_grad():
        a_n = mod(torch.tensor(obs / 2.0, dtype=torch.float32)[None]).mean
    np.testing.assert_allclose(pol.act(obs, x0), pol.action.to_physical(a_n.numpy()[0]), atol=1e-5)
    assert np.abs(a_n.numpy()).max() > 0.05  # the check compares something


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
    old = rewrite(good, tmp_path / "old.pt", lambda m: m.update(schema=99))
    with pytest.raises(ConfigError, match="schema 99 is not supported"):
        read_manifest(old)
    plain = tmp_path / "plain.zip"
    with zipfile.ZipFile(plain, "w") as zf:
        zf.writestr("hello.txt", "hi")
    with pytest.raises(ConfigError, match="not a quadrace policy export"):
        load_policy(plain)


def test_a_policy_file_is_data_and_sealed(tmp_path):
    good = _export(tmp_path / "p.pt")
    with zipfile.ZipFile(good) as zf:
        assert sorted(zf.namelist())[0] == "manifest.json"
        assert all(n == "manifest.json" or (n.startswith("weights/") and n.endswith(".npy")) for n in zf.namelist())

    def flip(arrays):
        w = arrays["net.0.weight"]
        w.reshape(-1)[:16] = -w.reshape(-1)[:16]

    for kw in (dict(change=lambda m: m.update(task="hover")), dict(weights=flip),
               dict(change=lambda m: m["action"]["high"].__setitem__(0, 30.0)),
               dict(change=lambda m: m["obs_norm"].update(clip=1.0))):
        with pytest.raises(ConfigError, match="checksum mismatch"):
            load_policy(rewrite(good, tmp_path / "t.pt", **kw))
    with pytest.raises(ConfigError, match="NaN or Infinity"):
        load_policy(rewrite(good, tmp_path / "n.pt", lambda m: m["obs_norm"].update(clip=float("nan"))))
    # an object array (pickle) inside is refused by the reader, not run
    with zipfile.ZipFile(good) as zin, zipfile.ZipFile(tmp_path / "obj.pt", "w") as zout:
        for item in zin.infolist():
            zout.writestr(item, zin.read(item))
        buf = io.BytesIO()
        np.save(buf, np.array([object()], dtype=object), allow_pickle=True)
        zout.writestr("weights/evil.npy", buf.getvalue())
    with pytest.raises(ConfigError, match=r"evil(.npy has dtype object| \()"):
        load_policy(tmp_path / "obj.pt")


@pytest.mark.parametrize("change, match", [
    (lambda m: m.update(task="parkour"), "task 'parkour' is not one of"),
    (lambda m: m.update(task="hover"), "does not match the manifest track"),
    (lambda m: m.update(obs_dim=35), "obs_dim 35"),
    (lambda m: m["action"]["high"].__setitem__(0, 500.0), "action bounds"),
    (lambda m: m["action"]["low"].__setitem__(1, -99.0), "action bounds"),
    (lambda m: m["obs_norm"].update(var=[-1.0] * 36), "obs_norm"),
    (lambda m: m["network"].update(hidden=[10**6]), "network.hidden"),
    (lambda m: m["network"].update(type="transformer"), "network block"),
    (lambda m: m["network"].update(hidden=[9]), "weights do not fit"),
])
def test_resealed_but_invalid_manifests_are_refused(tmp_path, change, match):
    bad = rewrite(_export(tmp_path / "p.pt"), tmp_path / "bad.pt", change, reseal=True)
    with pytest.raises(ConfigError, match=match):
        load_policy(bad)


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


def test_an_export_to_a_folder_is_refused_and_leaves_no_stray_file(tmp_path):
    folder = tmp_path / "exports"
    folder.mkdir()
    with pytest.raises(ConfigError, match="is a folder; name the file"):
        _export(folder)
    assert list(tmp_path.iterdir()) == [folder] and not list(folder.iterdir())
