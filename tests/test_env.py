"""Task + env: crashes, gate passing, reward formula, Gymnasium API, batching, determinism, action guards."""

import re

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from quadrace import ConfigError
from quadrace.env import CRASH_OUT_OF_BOX, EnvConfig, QuadRaceEnv, QuadRaceVectorEnv
from quadrace.rotations import quat_from_yaw, quat_to_matrix
from quadrace.sim import CRASH_GATE, CRASH_GROUND
from quadrace.tasks import racing
from quadrace.track import load_track

G = 9.81


def place(env, p, yaw=0.0, v=(0, 0, 0)):
    n = env.num_envs
    env.sim.set_state(np.arange(n), np.tile(p, (n, 1)), np.tile(quat_from_yaw(yaw), (n, 1)), np.tile(v, (n, 1)))


def hover(n=1):
    return np.tile([G, 0.0, 0.0, 0.0], (n, 1))


@pytest.mark.parametrize("track", ["circle", "hover", "splits", "vertical", "horizontal"])
def test_env_builds_steps_and_stays_finite(track):
    env = QuadRaceVectorEnv(track, 4, "realistic", seed=1)
    obs, _ = env.reset(seed=1)
    rng = np.random.default_rng(0)
    for _ in range(30):
        a = hover(4) + rng.normal(size=(4, 4)) * [3, 2, 2, 1]
        obs, r, term, trunc, info = env.step(a)
        assert np.all(np.isfinite(obs)) and np.all(np.isfinite(r))
    assert obs.shape == (4, env.obs_dim)


@pytest.mark.parametrize("track", ["circle", "hover"])
def test_single_env_passes_gymnasium_checker(track):
    check_env(QuadRaceEnv(track), skip_render_check=True)


def test_straight_flight_through_gate_counts_one_gate():
    env = QuadRaceVectorEnv("circle", 1, "nominal", seed=0)
    env.reset(seed=0)
    gate = env.track.gate_pos[0]  # (8, 0, 2), pass direction +y
    place(env, gate - np.array([0, 1.0, 0]), yaw=np.pi / 2, v=(0, 5.0, 0))
    passed_at, total = None, 0.0
    for k in range(20):  # 0.1 m per step: the gate plane is crossed in step 10 (k = 9)
        _, r, term, trunc, info = env.step(hover())
        total += r[0]
        if info["gate_index"][0] == 1 and passed_at is None:
            passed_at = k
            assert r[0] > 10.0 - 1.0  # the gate term (the paper's +10)
        assert not term[0]
    assert passed_at is not None and 8 <= passed_at <= 10
    assert env.gate_idx[0] == 1


def test_flight_beside_gate_does_not_count():
    env = QuadRaceVectorEnv("circle", 1, "nominal", seed=0)
    env.reset(seed=0)
    gate = env.track.gate_pos[0]
    place(env, gate + np.array([3.0, -2.0, 0]), yaw=np.pi / 2, v=(0, 5.0, 0))  # 3 m to the side
    for _ in range(20):
        _, _, term, _, info = env.step(hover())
    assert env.gate_idx[0] == 0


def test_crash_on_gate_bar_terminates_with_minus_10():
    env = QuadRaceVectorEnv("circle", 1, "nominal", seed=0)
    env.reset(seed=0)
    gate = env.track.gate_pos[0]
    # aim at the right bar: gate y axis = world -x for yaw 90 deg; the right bar is 0.85 m along -y_gate = +x
    place(env, gate + np.array([0.85, -1.0, 0.0]), yaw=np.pi / 2, v=(0, 4.0, 0))
    for _ in range(30):
        _, r, term, _, info = env.step(hover())
        if term[0]:
            break
    assert term[0]
    assert info["crash_reason"][0] == CRASH_GATE
    assert r[0] == -10.0


def test_ground_crash_and_out_of_box():
    env = QuadRaceVectorEnv("circle", 2, "nominal", seed=0)
    env.reset(seed=0)
    env.sim.set_state(np.arange(2), np.array([[0, 0, 0.3], [11.9, 0, 2.0]]), np.tile([1.0, 0, 0, 0], (2, 1)),
                      np.array([[0, 0, -3.0], [3.0, 0, 0]]))
    reasons = np.zeros(2, dtype=int)
    for _ in range(10):
        _, _, term, _, info = env.step(np.tile([0.0, 0, 0, 0], (2, 1)))
        reasons = np.where(term & (reasons == 0), info["crash_reason"], reasons)
    assert reasons[0] == CRASH_GROUND
    assert reasons[1] == CRASH_OUT_OF_BOX


def test_reward_equals_formula_on_scripted_trajectory():
    env = QuadRaceVectorEnv("circle", 1, "nominal", seed=0)
    env.reset(seed=0)
    g = env.track.gate_pos[0]
    place(env, g - np.array([0, 3.0, 0.3]), yaw=np.pi / 2, v=(0.5, 2.0, 0))
    rng = np.random.default_rng(3)
    for _ in range(15):
        p_prev = env.sim.state().p[0]
        a = hover() + rng.normal(size=(1, 4)) * [0.5, 0.5, 0.5, 0.3]
        _, r, term, _, info = env.step(a)
        st = env.sim.state()
        expected = np.linalg.norm(g - p_prev) - np.linalg.norm(g - st.p[0]) - 0.01 * np.linalg.norm(st.omega[0])
        assert info["gate_index"][0] == 0 and not term[0]
        assert r[0] == pytest.approx(expected, abs=1e-12)


def test_trajectory_rewards_match_step_rewards():
    track = load_track("circle")
    rng = np.random.default_rng(0)
    g = track.gate_pos[0]
    T, B = 6, 3
    p = g - np.array([0, 1.0, 0]) + np.cumsum(rng.normal(size=(T + 1, B, 3)) * 0.05 + [0, 0.4, 0], axis=0)
    w = rng.normal(size=(T, B, 3))
    idx = np.zeros(B, dtype=np.int64)
    r_traj = racing.trajectory_rewards(track, idx, p, w)
    for t in range(T):  # the sequential reference
        r, passed = racing.step_reward(track, idx, p[t], p[t + 1], w[t])
        np.testing.assert_allclose(r_traj[t], r, atol=1e-12)
        idx = idx + passed
    assert np.any(idx > 0)  # the scripted trajectories do pass the gate


def test_batched_equals_single_drone():
    starts = np.array([[7.0, -3.0, 2.0], [6.5, -2.0, 2.5], [8.2, -3.5, 1.5]])
    rng = np.random.default_rng(5)
    actions = hover(3)[None] + rng.normal(size=(25, 3, 4)) * [2, 1, 1, 0.5]
    batched = QuadRaceVectorEnv("circle", 3, "realistic", seed=0)
    batched.reset(seed=0)
    batched.sim.set_state(np.arange(3), starts, np.tile(quat_from_yaw(1.0), (3, 1)))
    traj_b = []
    for a in actions:
        batched.step(a)
        traj_b.append(batched.sim.state().p.copy())
    for i in range(3):
        single = QuadRaceVectorEnv("circle", 1, "realistic", seed=0)
        single.reset(seed=0)
        single.sim.set_state(np.array([0]), starts[i : i + 1], quat_from_yaw(1.0)[None])
        for t, a in enumerate(actions):
            single.step(a[i : i + 1])
            np.testing.assert_allclose(single.sim.state().p[0], traj_b[t][i], atol=1e-9)


def test_determinism_under_seed():
    def run(seed):
        env = QuadRaceVectorEnv("circle", 8, "realistic", seed=seed)
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        out = [obs]
        for _ in range(60):
            obs, *_ = env.step(hover(8) + rng.normal(size=(8, 4)) * 3)
            out.append(obs)
        return np.array(out)

    np.testing.assert_array_equal(run(7), run(7))
    assert not np.array_equal(run(7), run(8))


def test_nan_and_out_of_range_actions_never_reach_mujoco():
    env = QuadRaceVectorEnv("hover", 3, "nominal", seed=0)
    env.reset(seed=0)
    a = np.array([[np.nan, 0, 0, 0], [G, np.inf, 0, 0], [1e6, 50.0, -50.0, 9.0]])
    obs, r, term, trunc, info = env.step(a)
    assert np.all(np.isfinite(obs)) and np.all(np.isfinite(env.sim.d.xfrc_applied))
    assert info["action_nonfinite"].tolist() == [True, True, False]
    assert info["action_clipped"].tolist() == [False, False, True]
    assert env.stats == {"action_nonfinite": 2, "action_clipped": 1}
    clean, _, _ = env.sanitize_action(a)
    assert np.all(clean <= env.action_high) and np.all(clean >= env.action_low)


@pytest.mark.parametrize("shape", [(2, 8), (16,), (4, 4, 1), (1, 4), (4, 3), (5, 4)])
def test_batched_actions_of_another_shape_than_b_by_4_are_refused(shape):
    env = QuadRaceVectorEnv("hover", 4, "nominal", seed=0)
    env.reset(seed=0)
    with pytest.raises(ConfigError, match=re.escape(f"shape (4, 4), one [c, wx, wy, wz] row per drone, got shape "
                                                    f"{shape}")):
        env.step(np.full(shape, G))
    assert env.stats == {"action_nonfinite": 0, "action_clipped": 0} and env.steps.tolist() == [0, 0, 0, 0]


def test_the_single_env_refuses_an_action_of_another_shape_than_4():
    env = QuadRaceEnv("hover")
    env.reset(seed=0)
    for shape in ((1, 4), (8,), ()):
        with pytest.raises(ConfigError, match=re.escape(f"shape (4,), [c, wx, wy, wz], got shape {shape}")):
            env.step(np.full(shape, G))


def test_the_single_env_flags_a_nan_and_an_out_of_range_action_in_its_info():
    env = QuadRaceEnv("hover")
    env.reset(seed=0)
    *_, info = env.step(np.array([G, 0, 0, 0]))
    assert not info["action_nonfinite"] and not info["action_clipped"]
    *_, info = env.step(np.array([np.nan, 0, 0, 0]))
    assert info["action_nonfinite"] and not info["action_clipped"]
    *_, info = env.step(np.array([G, 50.0, 0, 0]))
    assert info["action_clipped"] and not info["action_nonfinite"]
    assert env.venv.stats == {"action_nonfinite": 1, "action_clipped": 1}


def test_autoreset_same_step_returns_final_obs():
    env = QuadRaceVectorEnv("hover", 2, "nominal", config=EnvConfig(time_limit=0.1), seed=0)
    env.reset(seed=0)
    for _ in range(5):
        obs, r, term, trunc, info = env.step(hover(2))
    assert np.all(trunc) and "final_obs" in info and info["_final_obs"].all()
    assert not np.allclose(obs, info["final_obs"])  # obs already belongs to the new episode
    assert np.all(env.steps == 0)


def test_hover_observation_layout():
    env = QuadRaceVectorEnv("hover", 1, "nominal", seed=0)
    env.reset(seed=0)
    place(env, [1.0, 2.0, 3.0], yaw=0.3, v=(0.1, 0.2, 0.3))
    obs = env._observe()[0]
    np.testing.assert_allclose(obs[:3], np.array([1, 2, 3.0]) - env.track.target, atol=1e-6)
    np.testing.assert_allclose(obs[3:6], [0.1, 0.2, 0.3], atol=1e-6)
    np.testing.assert_allclose(obs[6:15], quat_to_matrix(quat_from_yaw(0.3)).reshape(9), atol=1e-6)


def test_racing_observation_layout():
    env = QuadRaceVectorEnv("circle", 1, "nominal", seed=0)
    env.reset(seed=0)
    p = np.array([7.0, -3.0, 2.0])
    place(env, p, yaw=0.0)
    obs = env._observe()[0]
    corners = env.track.gate_corners()
    np.testing.assert_allclose(obs[12:24], (corners[0] - p).reshape(12), atol=1e-5)
    np.testing.assert_allclose(obs[24:36], (corners[1] - corners[0]).reshape(12), atol=1e-5)


def test_rate_limit_override_clips_commands():
    env = QuadRaceVectorEnv("hover", 1, "nominal", config=EnvConfig(rate_limits=(2.0, 2.0, 1.0)), seed=0)
    env.reset(seed=0)
    clean, _, clipped = env.sanitize_action(np.array([[G, 5.0, -5.0, 3.0]]))
    np.testing.assert_allclose(clean, [[G, 2.0, -2.0, 1.0]])
    assert clipped[0]


def test_gate_starts_place_drones_before_a_gate_and_never_count_as_laps():
    env = QuadRaceVectorEnv("circle", 64, "nominal", config=EnvConfig(gate_start_prob=1.0), seed=0)
    env.reset(seed=0)
    assert np.all(env.start_gate >= 1) and np.array_equal(env.gate_idx, env.start_gate)
    tr = env.track
    g = env.start_gate
    local = np.einsum("kji,kj->ki", tr.gate_rot[g], env.sim.state().p - tr.gate_pos[g])
    assert np.all((local[:, 0] <= -1.0 + 1e-6) & (local[:, 0] >= -3.0 - 1e-6))  # 1-3 m before its gate
    for _ in range(60):
        _, _, term, trunc, info = env.step(hover(64))
        if "episode_end" in info:
            assert not np.any(info["success"] & (info["start_gate"] > 0))
    assert np.any(env.gate_idx > env.start_gate)  # some fly through the gate they were aimed at


def test_reset_randomization_ranges_apply_per_drone():
    cfg = EnvConfig(mass_scale_range=(0.8, 1.2), motor_tau_range=(0.02, 0.04), latency_range=(0.0, 0.04))
    env = QuadRaceVectorEnv("hover", 16, "realistic", config=cfg, seed=0)
    env.reset(seed=0)
    m = env.sim.m.body_mass[env.sim.world.body_ids] / env.drone.mass
    assert np.all((m >= 0.8) & (m <= 1.2)) and np.unique(m).size == 16
    assert np.all((env.sim.aero.tau >= 0.02) & (env.sim.aero.tau <= 0.04))
    assert np.all(env.sim.delay_steps <= 16) and np.unique(env.sim.delay_steps).size > 1


@pytest.mark.parametrize("side", [3.0, 0.5])
def test_start_positions_are_uniform_in_the_start_cube(side):
    """Table I's starts: uniform in a cube of ``side`` m around the track's start centre, independently per axis.
    4,096 starts (16 resets x 256 drones): inside the cube, mean and variance of U(-side/2, side/2) (side^2 / 12)
    within 4 standard errors, a Kolmogorov-Smirnov distance below the 1 % critical value 1.63 / sqrt(n), the axes
    uncorrelated."""
    env = QuadRaceVectorEnv("horizontal", 256, config=EnvConfig(start_cube=side), seed=0)
    centre = env.task.start_centre()
    starts = []
    for k in range(16):
        env.reset(seed=k)
        starts.append(env.sim.state().p - centre)
    d = np.concatenate(starts)  # (4096, 3) m
    n = len(d)
    assert np.all(np.abs(d) <= side / 2 + 1e-9)
    var_u = side ** 2 / 12
    assert np.all(np.abs(d.mean(0)) < 4 * np.sqrt(var_u / n))
    assert np.all(np.abs(d.var(0) - var_u) < 4 * var_u * np.sqrt(0.8 / n))  # var of (x - mu)^2 is 0.8 var_u^2
    u = np.sort(d / side + 0.5, axis=0)  # on [0, 1]
    grid = np.arange(1, n + 1)[:, None] / n
    ks = np.maximum(np.abs(grid - u), np.abs(grid - 1 / n - u)).max(0)
    assert np.all(ks < 1.63 / np.sqrt(n)), ks
    c = np.corrcoef(d.T)
    assert np.all(np.abs(c[np.triu_indices(3, 1)]) < 4 / np.sqrt(n))
