"""Gymnasium registration: other RL libraries build the envs by id, without reading our code."""

import gymnasium as gym
import numpy as np
from gymnasium.utils.env_checker import check_env

import quadrace.registration  # noqa: F401  (registers the ids)
from quadrace.env import QuadRaceEnv, QuadRaceVectorEnv


def test_make_builds_the_single_drone_env_and_it_passes_the_checker():
    env = gym.make("quadrace/Racing-v0", track="circle")
    assert isinstance(env.unwrapped, QuadRaceEnv) and env.unwrapped.venv.track.name == "circle"
    check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    obs, r, term, trunc, _ = env.step(env.unwrapped.venv.hover_action.astype(np.float32))
    assert obs.shape == (36,) and np.isfinite(r)


def test_make_vec_builds_the_batched_world_and_hover_has_its_own_id():
    venv = gym.make_vec("quadrace/Racing-v0", num_envs=8, vectorization_mode="vector_entry_point")
    assert isinstance(venv, QuadRaceVectorEnv) and venv.num_envs == 8
    obs, _ = venv.reset(seed=0)
    obs, r, *_ = venv.step(np.tile(venv.hover_action, (8, 1)))
    assert obs.shape == (8, 36) and np.all(np.isfinite(r))
    hover = gym.make("quadrace.registration:quadrace/Hover-v0")
    assert hover.unwrapped.venv.task.name == "hover"
