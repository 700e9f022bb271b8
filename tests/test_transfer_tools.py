"""Tools for transfer: the smoothness term and metric, randomization profiles, the evaluation matrix."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from cli import main
from quadrace import ConfigError
from quadrace.drone import load_drone
from quadrace.env import EnvConfig, QuadRaceVectorEnv
from quadrace.randomization import load_profile, profile_from_dict
from quadrace.smoothness import command_smoothness

DT = 0.02
DRONE = load_drone("4s")


def _actions(wx):
    a = np.zeros((len(wx), 1, 4))
    a[:, 0, 0] = 9.81
    a[:, 0, 1] = wx
    return a


def test_smoothness_of_scripted_sequences():
    t = np.arange(200) * DT
    calm = command_smoothness(_actions(np.full(200, 0.5)), DT)
    assert calm["rate_delta_mean"] == 0.0 and calm["rate_hf_rms"] == pytest.approx(0.0, abs=1e-12)
    assert calm["rate_hf_fraction"] == 0.0
    slow = command_smoothness(_actions(2.0 * np.sin(2 * np.pi * 1.0 * t)), DT)
    assert slow["rate_hf_rms"] < 0.005 and slow["rate_hf_fraction"] < 1e-3  # Hann side lobes of a 1 Hz tone
    jitter = command_smoothness(_actions(2.0 * np.sin(2 * np.pi * 10.0 * t)), DT)
    assert jitter["rate_hf_rms"] == pytest.approx(2.0 / np.sqrt(6.0), rel=1e-3)  # one of 3 axes, RMS A / sqrt 2
    assert jitter["rate_hf_fraction"] == pytest.approx(1.0, abs=2e-3)
    padded = np.concatenate([_actions(2.0 * np.sin(2 * np.pi * 10.0 * t)), np.full((50, 1, 4), np.nan)])
    assert command_smoothness(padded, DT)["rate_hf_rms"] == pytest.approx(jitter["rate_hf_rms"])


@pytest.mark.parametrize("wx", [3.0 * np.arange(200) / 199, 2.0 * np.sin(2 * np.pi * 0.7 * np.arange(200) * DT)],
                         ids=["ramp", "0.7 Hz, not a whole number of periods"])
def test_smooth_commands_that_end_elsewhere_than_they_start_have_no_content_above_5_hz(wx):
    """A lap starts level and ends banked: the whole-episode FFT sees that end jump as a step and reports it
    above 5 Hz (the old estimate, kept as rate_hf_rms_periodogram); the Welch estimate must not."""
    s = command_smoothness(_actions(wx), DT)
    assert s["rate_hf_rms"] < 0.002
    assert s["rate_hf_rms_periodogram"] > 0.04  # what the leak looked like
    jitter = 0.3 * np.sin(2 * np.pi * 8.0 * np.arange(200) * DT)
    assert command_smoothness(_actions(wx + jitter), DT)["rate_hf_rms"] == pytest.approx(0.3 / np.sqrt(6.0), rel=0.02)


def test_action_rate_penalty_is_exactly_the_normalized_change_and_off_reproduces_the_reward():
    rng = np.random.default_rng(0)
    envs = [QuadRaceVectorEnv("hover", 4, "nominal", config=EnvConfig(action_rate_penalty=w), seed=3)
            for w in (0.0, 0.5)]
    for e in envs:
        e.reset(seed=3)
    prev = np.tile(envs[0].hover_action, (4, 1))
    half = 0.5 * (envs[0].action_high - envs[0].action_low)
    for _ in range(5):
        a = envs[0].hover_action + rng.normal(size=(4, 4)) * [1.0, 0.5, 0.5, 0.2]
        r0 = envs[0].step(a)[1]
        r1 = envs[1].step(a)[1]
        a_clean = np.clip(a, envs[0].action_low, envs[0].action_high)
        np.testing.assert_allclose(r0 - r1, 0.5 * np.sum(((a_clean - prev) / half) ** 2, axis=1), rtol=1e-9)
        prev = a_clean
    with pytest.raises(ConfigError, match="action_rate_penalty"):
        QuadRaceVectorEnv("hover", 1, config=EnvConfig(action_rate_penalty=-1.0))


@pytest.mark.parametrize("data,needle", [
    ({"mass": [0.9, 1.1]}, "unknown field 'mass'"),
    ({"mass_scale": [1.1, 0.9]}, "low 1.1 > high 0.9"),
    ({"mass_scale": 1.1}, r"\[low, high\]"),
    ({"thrust_coeff_scale": [0.2, 0.3]}, "thrust-to-weight"),
    ({"motor_tau": [-0.01, 0.03]}, "outside"),
    ({"model": "nominal", "latency": [0.0, 0.04]}, "only simulated on the realistic"),
    ({"model": "nominal", "drag_scale": [0.0, 1.0]}, "drag_scale is only simulated on the realistic"),
    ({"inflow_scale": [0.0, 2.5]}, "'inflow_scale' range"),
    ({"att_noise": [0.0, 0.5]}, "'att_noise' range"),
])
def test_bad_profiles_name_the_field(data, needle):
    with pytest.raises(ConfigError, match=needle) as exc:
        profile_from_dict(data, DRONE, "p.yaml")
    assert "p.yaml" in str(exc.value)


def test_shipped_profile_and_unknown_name():
    p = load_profile("transfer", DRONE)
    assert p.model == "realistic" and p.ranges["latency"] == (0.0, 0.04)
    with pytest.raises(ConfigError, match="built-in: transfer"):
        load_profile("nowhere", DRONE)


def test_profile_randomizes_the_training_plant_per_drone():
    from acmpc.config import TrainConfig
    from acmpc.ppo import make_env

    env = make_env(TrainConfig(track="hover", drones=16, randomize="transfer", aero_model="realistic"))
    env.reset(seed=1)
    k = env.sim.aero.k / DRONE.thrust_coeff
    assert 0.9 <= k.min() < k.max() <= 1.1 and np.ptp(k) > 0.05
    assert np.any(env.sim.delay_steps > 0)
    span = make_env(TrainConfig(track="hover", drones=64, randomize="transfer_span", aero_model="realistic"))
    span.reset(seed=1)
    assert span.sim.aero.inflow_scale.min() < 0.1 and span.sim.aero.inflow_scale.max() > 1.1
    assert span.sim.aero.drag_lin[:, 0].min() < 0.1 * DRONE.aero.drag_linear[0]
    with pytest.raises(ConfigError, match="--aero-model realistic"):
        make_env(TrainConfig(track="hover", drones=2, randomize="transfer"))


def test_eval_matrix_on_a_tiny_policy(tmp_path):
    from acmpc.config import TrainConfig
    from acmpc.ppo import Trainer
    from acmpc.transfer_matrix import evaluate_matrix, format_matrix

    cfg = TrainConfig(track="hover", agent="acmlp", drones=4, n_steps=10, iterations=1, hidden=[16, 16],
                      minibatch_size=40, epochs=1)
    Trainer(cfg, tmp_path / "r", quiet=True).train(progress=False)
    r = evaluate_matrix(tmp_path / "r", episodes=4)
    assert [c["cell"] for c in r["cells"]] == ["nominal", "realistic", "realistic+40ms", "realistic+px4_rate_loop",
                                            "realistic+px4_estimate", "randomized:transfer"]
    assert all(0.0 <= c["success_rate"] <= 1.0 and np.isfinite(c["rate_delta_mean"]) for c in r["cells"])
    assert json.loads((tmp_path / "r" / "eval_matrix.json").read_text())["profile"] == "transfer"
    assert (tmp_path / "r" / "eval_matrix.png").stat().st_size > 5000
    assert "realistic+40ms" in format_matrix(r)
    res = CliRunner().invoke(main, ["eval", str(tmp_path / "r"), "--matrix", "--profile", "nowhere"])
    assert res.exit_code == 2 and "unknown randomization profile 'nowhere'" in res.output
    # a shipped policy's card: export --card carries the run's training world and its matrix
    res = CliRunner().invoke(main, ["export", str(tmp_path / "r"), "--out", str(tmp_path / "p.qpol"), "--card"])
    assert res.exit_code == 0, res.output
    info = json.loads((tmp_path / "p.json").read_text())
    assert info["trained_on"] == "nominal world" and info["agent"] == "acmlp" and info["samples"] == 40
    assert info["license"] == "MIT"
    assert [c["cell"] for c in info["eval"]["cells"]][0] == "nominal" and info["config"]["track"] == "hover"
    (tmp_path / "r" / "eval_matrix.json").unlink()
    res = CliRunner().invoke(main, ["export", str(tmp_path / "r"), "--out", str(tmp_path / "q.qpol"), "--card"])
    assert res.exit_code == 2 and "--matrix' before writing a card" in res.output and not (tmp_path / "q.qpol").exists()


def test_a_card_of_a_selected_policy_counts_its_runs_samples(tmp_path):
    """RUN/best (the policy a selecting run ships) has no metrics of its own: its card takes the run's rows up
    to the selected iteration (samples, training time)."""
    from acmpc.config import TrainConfig
    from acmpc.ppo import Trainer
    from acmpc.transfer_matrix import evaluate_matrix

    cfg = TrainConfig(track="hover", agent="acmlp", drones=4, n_steps=10, iterations=2, hidden=[16, 16],
                      minibatch_size=40, epochs=1, select_every=1, select_episodes=2)
    Trainer(cfg, tmp_path / "r", quiet=True).train(progress=False)
    best = json.loads((tmp_path / "r" / "best" / "best.json").read_text())
    evaluate_matrix(tmp_path / "r" / "best", episodes=2)
    res = CliRunner().invoke(main, ["export", str(tmp_path / "r" / "best"), "--out", str(tmp_path / "p.qpol"),
                                    "--card"])
    assert res.exit_code == 0, res.output
    info = json.loads((tmp_path / "p.json").read_text())
    assert info["samples"] == best["samples"] > 0 and info["train_wall_min"] >= 0


def test_inertia_and_rate_gain_randomization_change_the_plant_as_asked():
    env = QuadRaceVectorEnv("hover", 2, "nominal", config=EnvConfig(inertia_scale_range=(2.0, 2.0),
                                                                     rate_gain_scale_range=(0.5, 0.5)), seed=0)
    ref = QuadRaceVectorEnv("hover", 2, "nominal", seed=0)
    for e in (env, ref):
        e.reset(seed=0)
    ids = env.sim.world.body_ids
    np.testing.assert_allclose(env.sim.m.body_inertia[ids], 2.0 * ref.sim.m.body_inertia[ids])
    np.testing.assert_allclose(env.sim.ctrl.gain, 0.5 * ref.sim.ctrl.gain)
    np.testing.assert_allclose(env.sim.ctrl.inertia, ref.sim.ctrl.inertia)  # the inner loop keeps its model
    for e in (env, ref):  # a 4 rad/s roll-rate step for 60 ms: the softer loop on the heavier body follows slower
        for _ in range(3):
            e.step(np.tile([DRONE.gravity, 4.0, 0.0, 0.0], (2, 1)))
    assert env.sim.qvel[0, 3] < 0.8 * ref.sim.qvel[0, 3]


def test_observation_noise_has_the_drawn_statistics_and_leaves_the_reward_alone():
    std = {"pos_noise_range": (0.05, 0.05), "vel_noise_range": (0.2, 0.2), "att_noise_range": (0.02, 0.02),
           "rate_noise_range": (0.1, 0.1)}
    noisy = QuadRaceVectorEnv("hover", 256, "nominal", config=EnvConfig(**std), seed=5)
    clean = QuadRaceVectorEnv("hover", 256, "nominal", seed=5)
    o_n, o_c = noisy.reset(seed=5)[0], clean.reset(seed=5)[0]
    assert not np.allclose(o_n, o_c)
    errs = []
    for _ in range(8):
        a = np.tile(noisy.hover_action, (256, 1))
        r_n, r_c = noisy.step(a)[1], clean.step(a)[1]
        np.testing.assert_allclose(r_n, r_c)  # the task scores the true state
        m, truth = noisy.mpc_state(), np.concatenate([noisy.sim.qpos, noisy.sim.qvel], axis=1)
        dq = np.abs(np.sum(m[:, 3:7] * truth[:, 3:7], axis=1))
        errs.append(np.concatenate([m[:, :3] - truth[:, :3], m[:, 7:10] - truth[:, 7:10], m[:, 10:13] - truth[:, 10:13],
                                    (2 * np.arccos(np.minimum(dq, 1.0)))[:, None]], axis=1))
    e = np.concatenate(errs)
    np.testing.assert_allclose(e[:, :3].std(), 0.05, rtol=0.05)
    np.testing.assert_allclose(e[:, 3:6].std(), 0.2, rtol=0.05)
    np.testing.assert_allclose(e[:, 6:9].std(), 0.1, rtol=0.05)
    assert abs(e[:, :9].mean()) < 0.01
    # rotation angle of a 3-D Gaussian rotation vector (sigma per axis): Maxwell, mean 2 sigma sqrt(2 / pi)
    np.testing.assert_allclose(e[:, 9].mean(), 0.02 * 2 * np.sqrt(2 / np.pi), rtol=0.05)
    p = profile_from_dict({"model": "nominal", "pos_noise": [0.0, 0.01], "rate_gain_scale": [0.7, 1.3]}, DRONE,
                          "n.yaml")
    assert p.env_overrides() == {"pos_noise_range": (0.0, 0.01), "rate_gain_scale_range": (0.7, 1.3)}


def test_estimator_drift_is_a_correlated_position_error_of_the_drawn_std_and_time_constant():
    """pos_drift: a Gauss-Markov position error (std 0.1 m, tau 0.3 s at 50 Hz: step correlation exp(-0.02/0.3));
    white noise of the same std would have a step correlation of 0. Resume keeps it exactly."""
    cfg = EnvConfig(pos_drift_range=(0.1, 0.1), pos_drift_tau=0.3)
    env = QuadRaceVectorEnv("hover", 256, "nominal", config=cfg, seed=3)
    env.reset(seed=3)
    a = np.tile(env.hover_action, (256, 1))
    errs, twin = [], None
    for k in range(40):
        env.step(a)
        if twin is not None:
            twin.step(a)
            np.testing.assert_array_equal(twin.mpc_state(), env.mpc_state())  # the drift resumes exactly
        if k == 20:
            twin = QuadRaceVectorEnv("hover", 256, "nominal", config=cfg, seed=99)
            twin.reset(seed=99)
            twin.set_state(env.get_state())
        errs.append(env.mpc_state()[:, :3] - env.sim.qpos[:, :3])
    e = np.stack(errs)  # (40, 256, 3); no episode of hover ends within 40 steps
    np.testing.assert_allclose(e.std(), 0.1, rtol=0.08)
    rho = np.mean(e[1:] * e[:-1]) / np.mean(e * e)
    np.testing.assert_allclose(rho, np.exp(-0.02 / 0.3), atol=0.02)
    p = profile_from_dict({"model": "nominal", "pos_drift": [0.0, 0.15]}, DRONE, "d.yaml")
    assert p.env_overrides() == {"pos_drift_range": (0.0, 0.15)}


def test_eval_pos_drift_reaches_the_world_of_an_exported_policy(monkeypatch):
    """`quadrace eval --policy NAME --pos-drift 0.1`: the estimator drift goes into the world's overrides."""
    import acmpc.evaluate

    seen = {}

    def fake(name, **kw):
        seen.update(kw["setup"].overrides or {})
        return None

    monkeypatch.setattr(acmpc.evaluate, "evaluate_controller", fake)
    r = CliRunner().invoke(main, ["eval", "--policy", "circle_acmlp_transfer", "--pos-drift", "0.1", "--episodes", "2"])
    assert r.exit_code == 0, r.output
    assert seen["pos_drift_range"] == (0.1, 0.1)
    bad = CliRunner().invoke(main, ["eval", "--policy", "circle_acmlp_transfer", "--pos-drift", "-1"])
    assert bad.exit_code == 2 and "--pos-drift" in bad.output


def test_every_plant_parameter_is_a_profile_field_and_an_env_range():
    """quadrace.sim.Randomization is the one list: each field has profile bounds, an EnvConfig range, and a
    profile naming it changes that drone's plant."""
    import dataclasses

    from quadrace.randomization import FIELDS, REALISTIC_ONLY
    from quadrace.sim import PLANT_PARAMETERS, Randomization
    from quadrace.track import load_track

    env_fields = {f.name for f in dataclasses.fields(EnvConfig)}
    for f in dataclasses.fields(Randomization):
        lo, hi = f.metadata["bounds"]
        assert FIELDS[f.name] == (lo, hi) and lo < hi, f.name
        assert f"{f.name}_range" in env_fields, f"EnvConfig has no {f.name}_range"
    assert set(REALISTIC_ONLY) == {"latency", "drag_scale", "inflow_scale"}
    assert PLANT_PARAMETERS[0] == "inertia_scale"  # the draw order that recorded results were drawn in
    drone = load_drone("4s")
    p = profile_from_dict({"model": "realistic", "rate_gain_scale": [1.5, 1.5], "inertia_scale": [2.0, 2.0]},
                          drone, "t")
    env = QuadRaceVectorEnv(load_track("circle"), 2, "realistic", drone, EnvConfig(**p.env_overrides()), seed=0)
    env.reset(seed=0)
    np.testing.assert_allclose(env.sim.ctrl.gain, 1.5 * np.broadcast_to(drone.rate_gain, env.sim.ctrl.gain.shape))
    np.testing.assert_allclose(env.sim.m.body_inertia[env.sim.world.body_ids], 2.0 * env.sim._nominal_inertia)
