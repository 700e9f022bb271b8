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
    obs, r, term, trunc, _ = env.step(env.unwrapped.venv.hover_action.astype(np.float32))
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
    obs, r, *_ = venv.step(np.tile(venv.hover_action, (8, 1)))
    assert obs.shape == (8, 36) and np.all(np.isfinite(r))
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
    obs, r, dones, infos = venv.step(np.tile(venv.env.hover_action, (8, 1)).astype(np.float32))
    assert obs.dtype == np.float32 and obs.shape == (8, venv.env.obs_dim) and len(infos) == 8
