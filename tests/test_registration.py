"""Gymnasium registration: other RL libraries build the envs by id, without reading our code."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import quadrace.registration  # noqa: F401  (registers the ids)
from quadrace import ConfigError
from quadrace.env import QuadRaceEnv, QuadRaceVectorEnv


def test_make_builds_the_single_drone_env_and_it_passes_the_checker():
    env = gym.make("quadrace/Racing-v0", track="circle")
    assert isinstance(env.unwrapped, QuadRaceEnv) and env.unwrapped.venv.track.name == "circle"
    check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    obs, r, term, trunc, _ = env.step(np.zeros(4, np.float32))  # the normalized space: 0 = hover
    assert obs.shape == (36,) and np.isfinite(r)


def test_import_quadrace_registers_the_ids_and_import_quadrace_registration_still_works():
    import subprocess
    import sys

    for stmt in ("import quadrace", "import quadrace.registration", "from quadrace.env import QuadRaceEnv"):
        code = f"import gymnasium; {stmt}; print(sorted(i for i in gymnasium.registry if i.startswith('quadrace/')))"
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
        assert out.returncode == 0 and out.stdout.split("\n")[0] == "['quadrace/Hover-v0', 'quadrace/Racing-v0']", \
            (stmt, out.stdout, out.stderr)


@pytest.mark.parametrize("env_id", ["quadrace/Racing-v0", "quadrace/Hover-v0"])
def test_max_episode_steps_is_the_tracks_time_limit_in_control_steps(env_id):
    from gymnasium.wrappers import TimeLimit

    spec = gym.spec(env_id)
    own = QuadRaceVectorEnv(spec.kwargs["track"], 1)
    assert spec.max_episode_steps == own.max_steps == round(own.track.time_limit / own.sim.control_dt)
    env = gym.make(env_id)
    assert isinstance(env, TimeLimit) and env.spec.max_episode_steps == own.max_steps
    venv = gym.make_vec(env_id, num_envs=2, vectorization_mode="vector_entry_point")
    assert venv.max_steps == own.max_steps
    assert gym.make_vec(env_id, num_envs=2, vectorization_mode="vector_entry_point", max_episode_steps=7).max_steps == 7
    with pytest.raises(ConfigError, match="max_episode_steps"):
        QuadRaceVectorEnv("hover", 1, max_episode_steps=0)


def test_make_vec_builds_the_batched_world_and_hover_has_its_own_id():
    venv = gym.make_vec("quadrace/Racing-v0", num_envs=8, vectorization_mode="vector_entry_point")
    assert isinstance(venv, QuadRaceVectorEnv) and venv.num_envs == 8
    obs, _ = venv.reset(seed=0)
    obs, r, *_ = venv.step(np.zeros((8, 4), np.float32))
    assert obs.shape == (8, 36) and np.all(np.isfinite(r)) and not venv.stats["action_clipped"]
    hover = gym.make("quadrace.registration:quadrace/Hover-v0")
    assert hover.unwrapped.venv.task.name == "hover"


def _crashing_action(venv):
    """Zero thrust: every drone falls and crashes on the ground within ~1 s."""
    a = np.tile(venv.hover_action, (venv.num_envs, 1))
    a[:, 0] = 0.0
    return a


def test_gymnasium_vector_wrappers_work_on_the_batched_world():
    """RecordEpisodeStatistics (our info keys stay out of its reserved names) and NormalizeObservation (needs
    the NEXT_STEP autoreset mode) run on the batched world and agree with the env's own episode counters."""
    from gymnasium.wrappers.vector import NormalizeObservation, RecordEpisodeStatistics

    env = QuadRaceVectorEnv("circle", 4, seed=0, autoreset_mode="NextStep")
    wrapped = RecordEpisodeStatistics(NormalizeObservation(env))
    wrapped.reset(seed=1)
    a = _crashing_action(env)
    seen = 0
    for _ in range(200):
        obs, r, term, trunc, info = wrapped.step(a)
        assert np.all(np.isfinite(obs))
        if "episode" in info:
            m = info["_episode"]
            assert np.array_equal(info["episode"]["l"][m], info["episode_length"][m])
            np.testing.assert_allclose(info["episode"]["r"][m], info["episode_return"][m], rtol=1e-5)
            seen += int(m.sum())
        if seen >= 4:
            break
    assert seen >= 4
    same = RecordEpisodeStatistics(QuadRaceVectorEnv("circle", 2, seed=0))  # SAME_STEP also works with it
    same.reset(seed=0)
    for _ in range(100):
        *_, info = same.step(_crashing_action(same.unwrapped))
        if "episode" in info:
            break
    assert "episode" in info and np.all(info["episode"]["l"][info["_episode"]] > 0)


def test_next_step_autoreset_returns_the_final_obs_then_resets_without_scoring():
    env = QuadRaceVectorEnv("circle", 2, seed=0, autoreset_mode="NextStep")
    env.reset(seed=3)
    a = _crashing_action(env)
    for _ in range(200):
        obs, r, term, trunc, info = env.step(a)
        if term[0]:
            break
    assert term[0] and "final_obs" not in info
    assert info["crash_reason"][0] == 1 and env.steps[0] > 0  # not reset yet: obs is the crashed drone's
    assert np.array_equal(obs[0], env._observe()[0])
    obs2, r2, term2, trunc2, info2 = env.step(a)  # the reset step: first observation, reward 0, not ended
    assert r2[0] == 0.0 and not term2[0] and not trunc2[0] and env.steps[0] == 0
    assert np.array_equal(obs2[0], env._observe()[0])  # the observation of the drone as it is now (reset)
    with pytest.raises(ConfigError, match="autoreset_mode"):
        QuadRaceVectorEnv("circle", 1, autoreset_mode="sometimes")


def test_single_env_refuses_to_step_after_the_episode_ended():
    env = QuadRaceEnv("circle")
    with pytest.raises(gym.error.ResetNeeded):
        env.step(env.action_space.sample())
    env.reset(seed=0)
    a = env.venv.hover_action.astype(np.float32).copy()
    a[0] = 0.0
    for _ in range(200):
        *_, term, trunc, _ = env.step(a)
        if term or trunc:
            break
    assert term
    with pytest.raises(gym.error.ResetNeeded, match="reset"):
        env.step(a)
    env.reset(seed=1)
    env.step(a)  # fine again


def test_sb3_ppo_runs_a_few_updates_on_the_batched_world(tmp_path):
    """Stable-Baselines3's PPO accepts the adapter as a VecEnv (no per-drone Python envs) and learns from it."""
    pytest.importorskip("stable_baselines3")
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import configure
    from stable_baselines3.common.vec_env import VecEnv, VecNormalize

    from quadrace.sb3_vec_env import QuadRaceSB3VecEnv

    torch.manual_seed(0)
    venv = QuadRaceSB3VecEnv(QuadRaceVectorEnv("hover", 8, seed=0))
    assert isinstance(venv, VecEnv) and venv.num_envs == 8
    model = PPO("MlpPolicy", VecNormalize(venv), n_steps=32, batch_size=64, n_epochs=2, seed=0, device="cpu",
                policy_kwargs={"net_arch": [32, 32]})
    model.set_logger(configure(str(tmp_path / "sb3"), []))  # not SB3's default folder in /tmp, left behind
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(total_timesteps=3 * 8 * 32)
    assert model.num_timesteps == 3 * 8 * 32
    assert any(not torch.equal(a, b) for a, b in zip(before, model.policy.parameters(), strict=True))
    assert len(model.ep_info_buffer) > 0  # episode infos reached SB3's logger (hover episodes end by crashing)
    assert len(model.ep_success_buffer) > 0  # SB3's success rate: it reads infos[i]["is_success"] at episode ends
    obs = venv.reset()
    assert venv.action_space == gym.spaces.Box(-1.0, 1.0, (4,), np.float32)  # normalized over the physical env
    obs, r, dones, infos = venv.step(np.zeros((8, 4), np.float32))
    assert obs.dtype == np.float32 and obs.shape == (8, venv.env.obs_dim) and len(infos) == 8
    np.testing.assert_array_equal(venv.env.prev_action, np.tile(venv.env.hover_action, (8, 1)))  # 0 = hover
    physical = QuadRaceSB3VecEnv(QuadRaceVectorEnv("hover", 2, seed=0), action_space="physical")
    assert physical.action_space == physical.env.single_action_space


# ---------------------------------------------------------------- the normalized action space (outside learners)
def test_the_ids_default_to_the_normalized_action_space_and_the_physical_one_is_an_option():
    box = gym.spaces.Box(-1.0, 1.0, (4,), np.float32)
    for env_id in ("quadrace/Racing-v0", "quadrace/Hover-v0"):
        assert gym.make(env_id).action_space == box
        venv = gym.make_vec(env_id, num_envs=3, vectorization_mode="vector_entry_point")
        assert venv.single_action_space == box and venv.action_space.shape == (3, 4)
    own = QuadRaceVectorEnv("hover", 1)  # the class default: the world's physical space, as before
    assert own.action_mode == "physical"
    physical = gym.make("quadrace/Hover-v0", action_space="physical").action_space
    assert physical == own.single_action_space and physical.dtype == np.float32
    np.testing.assert_array_equal(physical.low, np.float32([0.0, -10.0, -10.0, -4.0]))
    np.testing.assert_array_equal(physical.high, np.float32([own.drone.accel_max, 10.0, 10.0, 4.0]))
    vec = gym.make_vec("quadrace/Hover-v0", num_envs=2, vectorization_mode="vector_entry_point",
                       action_space="physical")
    assert vec.single_action_space == own.single_action_space
    with pytest.raises(ConfigError, match="action_space"):
        QuadRaceVectorEnv("hover", 1, action_space="unit")


def test_normalized_plus_minus_one_are_the_physical_bounds_and_zero_is_hover():
    env = QuadRaceVectorEnv("hover", 5, seed=0, action_space="normalized")
    env.reset(seed=0)
    a_n = np.float32([[0, 0, 0, 0], [1, 1, 1, 1], [-1, -1, -1, -1], [0.5, -0.5, 0.25, 1], [2, 0, 0, np.nan]])
    a, bad, clipped = env.sanitize_action(a_n)
    np.testing.assert_array_equal(a[0], env.hover_action)
    np.testing.assert_array_equal(a[1], env.action_high)  # exact: +-1 is not a clipped action
    np.testing.assert_array_equal(a[2], env.action_low)
    g, c_max = env.drone.gravity, env.drone.accel_max
    np.testing.assert_allclose(a[3], [0.5 * g + 0.5 * c_max, -5.0, 2.5, 4.0])  # thrust: two slopes around g
    np.testing.assert_array_equal(a[4], env.hover_action)  # a non-finite action is the hover command
    assert bad.tolist() == [False] * 4 + [True] and clipped.tolist() == [False] * 5
    _, _, clipped = env.sanitize_action(np.float32([[2, 0, 0, 0]] * 5))
    assert clipped.all()  # beyond +-1: clipped to the bound and counted, as a physical action beyond its bound
    np.testing.assert_allclose(env.action_map.to_normalized(env.action_map.to_physical(a_n[:4])), a_n[:4],
                               atol=1e-7)


def test_zero_normalized_action_hovers_from_a_level_start_at_rest():
    env = gym.make("quadrace/Hover-v0")
    env.reset(seed=0)
    venv = env.unwrapped.venv
    start = np.array([[0.0, 0.0, 2.0, 1.0, 0, 0, 0, 0, 0, 0, 0, 0, 0]])  # level, at rest, 2 m up
    venv.place(start)
    for _ in range(25):  # 0.5 s
        *_, term, trunc, _ = env.step(np.zeros(4, np.float32))
        assert not (term or trunc)
    assert abs(venv.sim.qpos[0, 2] - 2.0) < 0.01 and np.linalg.norm(venv.sim.qvel[0, :3]) < 0.05
