"""Export of real trainer checkpoints (AC-MPC: cost map + rebuilt MPC; AC-MLP: traced actor) and the flight loader.

The exported policy must give the training stack's deterministic action (``acmpc.build.load_run`` + actor mean
through ``ActionScale``, with the rollout's warm start) on the same obs/state; MPC failures must reach the flight
runtime's safety trigger; the loader refuses tampered MPC blocks.
"""

import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from hil.export import export_run, load_policy, read_manifest
from hil.runtime import Flight, FlightConfig, PolicyRunner
from hil.state import VehicleState
from hil.testing import rewrite_policy_file
from quadrace import ConfigError
from quadrace.drone import load_drone
from quadrace.track import load_track

VARIANTS = {
    "acmpc": dict(agent="acmpc"),
    "acmpc_ctbr_chol": dict(agent="acmpc", mpc_model="ctbr", cost="cholesky"),
    "acmpc_rate_inverse": dict(agent="acmpc", mpc_rate_map="rate_loop_inverse"),
    "acmpc_ctbr_loop": dict(agent="acmpc", mpc_model="ctbr_loop"),
    "acmlp": dict(agent="acmlp"),
}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    from acmpc.config import TrainConfig
    from acmpc.ppo import Trainer

    out = {}
    for name, kw in VARIANTS.items():
        cfg = TrainConfig(track="hover", drones=4, n_steps=10, iterations=1, hidden=[16, 16], minibatch_size=40,
                          epochs=1, **kw)
        run = tmp_path_factory.mktemp(name)
        Trainer(cfg, run, quiet=True).train(progress=False)
        out[name] = (run, export_run(run, run / "policy.pt"))
    return out


def _states(nx, steps, seed=0):
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        q = np.array([1.0, 0, 0, 0]) + 0.15 * rng.normal(size=4)
        x = np.r_[np.array([0.0, 0, 5]) + rng.normal(size=3), q / np.linalg.norm(q), 0.5 * rng.normal(size=6)]
        yield x[:nx]


@pytest.mark.parametrize("name", list(VARIANTS))
def test_exported_action_equals_training_stack(runs, name):
    from acmpc.build import load_run
    from acmpc.policy import ActionScale
    from acmpc.ppo import make_env
    from quadrace.rotations import quat_to_matrix
    from quadrace.tasks import hover

    run, path = runs[name]
    pol = load_policy(path, expect_drone=load_drone("4s"))
    cfg, agent, norm = load_run(run)
    env = make_env(cfg, num_envs=1)
    scale = ActionScale.for_env(env)
    is_mpc = cfg.agent == "acmpc"
    assert pol.kind == ("acmpc" if is_mpc else "mlp") and pol.obs_dim == env.obs_dim
    u_prev = agent.actor.hover_u(1) if is_mpc else None
    for x0 in _states(pol.nx, 6):
        omega = x0[10:13] if pol.nx == 13 else np.zeros(3)
        obs = hover.observation(env.track.target, x0[None, :3], quat_to_matrix(x0[3:7])[None], x0[None, 7:10],
                                omega[None])[0]
        with torch.no_grad():
            x0_t = torch.as_tensor(x0[None], dtype=torch.float32)
            out = agent.actor(torch.as_tensor(norm.normalize(obs[None])), x0_t, u_prev)
        ref = scale.to_physical(out.mean.numpy())[0]
        if is_mpc:  # the rollout's warm start: previous solution shifted by one stage
            u_prev = torch.cat([out.u[1:], out.u[-1:]], dim=0).float()
        got = pol.step(obs, x0)
        np.testing.assert_allclose(got.action, ref, atol=1e-5, rtol=0)
        assert not got.failed
        if is_mpc:
            assert got.failed == bool(out.failed[0]) and got.iters == int(out.iters[0])
    assert pol.stats["steps"] == 6 and pol.stats["mpc_failures"] == 0
    pol.reset()  # after a reset the warm start is hover again: same as a fresh load
    fresh = load_policy(path)
    x0 = next(_states(pol.nx, 1, seed=3))
    obs = np.random.default_rng(1).normal(size=pol.obs_dim)
    np.testing.assert_allclose(pol.act(obs, x0), fresh.act(obs, x0), atol=1e-7)


def test_manifest_records_the_mpc(runs):
    m = read_manifest(runs["acmpc"][1])
    assert m["schema"] == 3 and m["kind"] == "acmpc" and m["nx"] == 13
    mpc = m["mpc"]
    assert (mpc["horizon"], mpc["model"], mpc["integrator"], mpc["dt"]) == (2, "rotor", "rk4", 0.02)
    assert mpc["settings"]["max_iter"] == 5 and mpc["settings"]["tol"] == 1e-3
    assert mpc["centred"] == "positions" and mpc["warm_start"] == "shift" and mpc["action_map"] == "rotor"
    assert mpc["mass"] == 0.752 and len(mpc["tau_ref"]) == 17 and mpc["tau_ref"][3] == 1.0
    assert read_manifest(runs["acmpc_ctbr_chol"][1])["nx"] == 10
    assert read_manifest(runs["acmlp"][1])["mpc"] is None


def test_mpc_failure_reaches_the_safety_trigger(runs):
    pol = load_policy(runs["acmpc"][1])
    x0 = next(_states(13, 1))
    out = pol.step(np.full(pol.obs_dim, np.nan), x0)  # NaN observation -> NaN cost -> solver fails, falls back
    assert out.failed and np.all(np.isfinite(out.action)) and pol.stats["mpc_failures"] == 1
    # the flight runtime: a corrupted cost map (NaN weights) fails the solve -> trigger "solver" -> Land
    track = load_track("hover")
    runner = PolicyRunner(str(runs["acmpc"][1]), load_drone("4s"), track)
    flight = Flight(FlightConfig(hil="px4-sitl"), load_drone("4s"), track, runner, echo=lambda _: None)
    s = VehicleState(t=0.0, p=track.target.copy(), q=np.array([1.0, 0, 0, 0]), v=np.zeros(3))
    action, trig = flight.race_tick(s)
    assert trig is None and runner.solver_ok and np.all(np.isfinite(action))
    with torch.no_grad():
        next(runner.exported.module.parameters()).fill_(float("nan"))
    action, trig = flight.race_tick(s)
    assert np.all(np.isfinite(action)) and not runner.solver_ok
    assert trig is not None and trig.cause == "solver" and trig.action == "land"
    flight._policy_summary()
    assert flight.result.mpc_failures == 1 and flight.result.policy_ms["mean"] > 0


@pytest.mark.parametrize("change, match", [
    (lambda m: m.update(schema=1), "schema 1 is not supported"),
    (lambda m: m.update(kind="transformer"), "unknown policy kind"),
    (lambda m: m["mpc"].update(dt=0.05), "this flight's control loop"),
    (lambda m: m["mpc"].update(integrator="euler"), "checksum mismatch"),  # not resealed: any edit is caught
    (lambda m: m["mpc"]["settings"].update(max_iter=10**6), "max_iter"),
    (lambda m: m["mpc"]["settings"].update(tol=1e300), "tol"),
    (lambda m: m.update(mpc=None), "without its mpc block"),
    (lambda m: m["mpc"].pop("horizon"), "lacks mpc.horizon"),
    (lambda m: m["mpc"].update(model="quadratic", action_map="quadratic"), "unsupported MPC model"),
    (lambda m: m["mpc"]["settings"].update(warp_drive=True), "unknown MPC solver settings"),
    (lambda m: m["mpc"].update(centred="none"), "unsupported MPC convention"),
    (lambda m: m["mpc"].update(mass=1.0), "mass"),
    (lambda m: m.update(nx=10), "nx 10 does not match"),
    (lambda m: m["mpc"].update(horizon=3), "do not match the MPC block"),  # the cost map emits 2 stages
    (lambda m: m["mpc"]["tau_ref"].__setitem__(13, 0.0), "tau_ref"),
])
def test_loader_refuses_tampered_acmpc_exports(runs, tmp_path, change, match):
    bad = rewrite_policy_file(runs["acmpc"][1], tmp_path / "bad.pt", change, reseal="checksum" not in match)
    with pytest.raises(ConfigError, match=match):
        if "control loop" in match:
            track = load_track("hover")
            Flight(FlightConfig(hil="px4-sitl"), load_drone("4s"), track, PolicyRunner(str(bad), load_drone("4s"),
                                                                                       track))
        else:
            load_policy(bad)


@pytest.mark.parametrize("change, match", [
    (lambda m: m["mpc"]["rate_lead"].__setitem__(0, 1.0), "rate_lead must be"),
    (lambda m: m["mpc"].pop("rate_lead"), "rate_lead must be"),
    (lambda m: m["mpc"].update(rate_lead=[True, 3.0, 5.5]), "rate_lead must be"),
    (lambda m: m["mpc"].update(action_map="rotor+rate_loop_forward"), "unsupported MPC model / action map"),
])
def test_loader_refuses_a_tampered_rate_map(runs, tmp_path, change, match):
    """The rate-loop inverse's factors are the manifest drone's (a policy would otherwise over- or under-rotate)."""
    src = runs["acmpc_rate_inverse"][1]
    m = read_manifest(src)
    assert m["mpc"]["action_map"] == "rotor+rate_loop_inverse"
    np.testing.assert_allclose(m["mpc"]["rate_lead"], [3.033, 3.033, 5.517], atol=1e-3)  # 4s, K 20/20/10, 50 Hz
    with pytest.raises(ConfigError, match=match):
        load_policy(rewrite_policy_file(src, tmp_path / "bad.pt", change, reseal=True))


@pytest.mark.parametrize("change", [
    lambda m: m["mpc"]["rate_gain"].__setitem__(0, 40.0),
    lambda m: m["mpc"].pop("rate_gain"),
    lambda m: m["mpc"].update(rate_gain="fast"),
])
def test_loader_refuses_a_ctbr_loop_export_for_another_rate_loop(runs, tmp_path, change):
    """A ctbr_loop model plans with the rate loop's gains: the manifest's must be its drone's."""
    src = runs["acmpc_ctbr_loop"][1]
    m = read_manifest(src)
    assert m["mpc"]["model"] == m["mpc"]["action_map"] == "ctbr_loop" and m["nx"] == 13
    np.testing.assert_allclose(m["mpc"]["rate_gain"], load_drone("4s").rate_gain)
    with pytest.raises(ConfigError, match="rate_gain must be"):
        load_policy(rewrite_policy_file(src, tmp_path / "bad.pt", change, reseal=True))


def test_cli_export_and_bench_policy(runs, tmp_path):
    from cli import main

    run = runs["acmpc"][0]
    cli = CliRunner()
    r = cli.invoke(main, ["export", str(run), "--out", str(tmp_path / "p.pt")])
    assert r.exit_code == 0, r.output
    r = cli.invoke(main, ["bench", "policy", str(tmp_path / "p.pt"), "--steps", "50", "--json"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.output.strip().splitlines()[-1])
    # no timing bound here (timed tests are flaky on a shared machine); `quadrace bench policy` reports it
    assert res["kind"] == "acmpc" and 0 < res["mean_ms"] <= res["p99_ms"] and res["mpc_failures"] == 0
    r = cli.invoke(main, ["export", str(tmp_path / "no_run"), "--out", str(tmp_path / "x.pt")])
    assert r.exit_code != 0 and "checkpoint" in r.output


def test_dry_run_flight_of_an_exported_policy_against_scripted_px4(runs):
    """The whole runtime up to arming with a data-only policy file: connect (link locked to PX4), parameters,
    ODOMETRY state, checklist, 2 s of the policy on the live state, idle setpoints; nothing armed."""
    from hil.mavlink_io import MavLink
    from hil.offboard import Offboard
    from hil.testing import ScriptedPx4Offboard

    link = MavLink("udpin://127.0.0.1:0")
    peer = ScriptedPx4Offboard(link.port)
    peer.start()
    try:
        track = load_track("hover")
        runner = PolicyRunner(str(runs["acmpc"][1]), load_drone("4s"), track)
        flight = Flight(FlightConfig(hil="px4-sitl", dry_run=True, connect_timeout=5.0, state_timeout=5.0),
                        load_drone("4s"), track, runner, echo=lambda _: None)
        r = flight.run(Offboard(link))
    finally:
        peer.stop_flag.set()
        peer.join(2)
        link.close()
    assert "dry run: not armed" in r.notes and not peer.armed
    assert link.locked_peer is not None and r.link["foreign_datagrams"] == 0
    assert peer.params["COM_OBL_RC_ACT"][1] == 6  # the safety parameters were set on "PX4"
    assert len(flight.log.rows) == 100 and runner.stats["steps"] == 100 and runner.stats["mpc_failures"] == 0
    assert len(peer.setpoints) >= 100
