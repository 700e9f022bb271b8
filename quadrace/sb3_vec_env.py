"""Stable-Baselines3 ``VecEnv`` over the batched world: ``QuadRaceSB3VecEnv(QuadRaceVectorEnv(...))``.

SB3 steps a ``VecEnv``; without this adapter a user wraps 100 single-drone envs in a ``DummyVecEnv`` (100 MuJoCo
worlds stepped in a Python loop). Here one batched ``QuadRaceVectorEnv`` (SAME_STEP autoreset, SB3's own
convention) runs every drone, and the adapter only translates: ``dones = terminated | truncated``,
``infos[i]["terminal_observation"]`` and ``infos[i]["TimeLimit.truncated"]`` for drones that ended, and
``infos[i]["episode"] = {"r", "l", "t"}`` as ``VecMonitor`` would write it (so SB3's ``ep_rew_mean`` logging
works without another wrapper), ``infos[i]["is_success"]`` (SB3's success rate), plus our ``success`` (the same
flag), ``gates_passed`` and ``lap_time``.
Actions: ``action_space="normalized"`` (default, what SB3's policies expect) is Box [-1, 1]^4 float32, 0 = hover,
+-1 = the physical bounds (``quadrace.action_map``), whatever space the wrapped env was built with (the adapter maps
when they differ); ``"physical"``: [c (m/s^2), wx, wy, wz (rad/s)].
SB3's API needs one info dict per drone: building the list is the only per-drone Python work (empty dicts,
filled for the drones that ended).

Needs the optional ``stable-baselines3`` package (``pip install quadrace[sb3]``).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from quadrace import ConfigError
from quadrace.action_map import ActionMap, check_action_space
from quadrace.env import QuadRaceVectorEnv

try:
    from stable_baselines3.common.vec_env.base_vec_env import VecEnv
except ImportError:  # pragma: no cover - exercised by the message test only when SB3 is missing
    raise ImportError("quadrace.sb3_vec_env needs Stable-Baselines3: pip install 'quadrace[sb3]'") from None


class QuadRaceSB3VecEnv(VecEnv):
    """All drones of a :class:`QuadRaceVectorEnv` as one SB3 ``VecEnv`` (observations float32 (B, obs_dim))."""

    def __init__(self, env: QuadRaceVectorEnv, action_space: str = "normalized"):
        if env.metadata["autoreset_mode"].name != "SAME_STEP":
            raise ConfigError("QuadRaceSB3VecEnv needs the vector env's SAME_STEP autoreset (SB3's convention)")
        self.env = env
        self.render_mode = env.render_mode
        self.action_mode = check_action_space(action_space)
        # (B, 4) this adapter's actions -> the wrapped env's; None when both use the same space
        self._to_env = None
        if self.action_mode != env.action_mode:
            m = env.action_map
            self._to_env = m.to_physical if self.action_mode == "normalized" else m.to_normalized
        if self.action_mode == "normalized":
            space = ActionMap.space()
        else:
            space = gym.spaces.Box(env.action_low.astype(np.float32), env.action_high.astype(np.float32),
                                   dtype=np.float32)
        super().__init__(env.num_envs, env.single_observation_space, space)
        self._actions: np.ndarray | None = None
        self._t0 = time.perf_counter()

    # ---------------------------------------------------------------- stepping
    def reset(self) -> np.ndarray:
        seed = self._seeds[0]  # one world, one RNG: the first seed given to VecEnv.seed() seeds all drones
        obs, _ = self.env.reset(seed=seed)
        self._reset_seeds()
        self._reset_options()
        return obs.astype(np.float32)

    def step_async(self, actions: np.ndarray) -> None:
        a = np.asarray(actions)
        self._actions = a if self._to_env is None else self._to_env(a)

    def step_wait(self):
        if self._actions is None:
            raise RuntimeError("step_wait() without step_async()")
        obs, reward, terminated, truncated, info = self.env.step(self._actions)
        self._actions = None
        dones = terminated | truncated
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        if "episode_end" in info:
            t = round(time.perf_counter() - self._t0, 6)
            final = info["final_obs"].astype(np.float32)
            for i in np.flatnonzero(dones):
                infos[i] = {
                    "terminal_observation": final[i],
                    "TimeLimit.truncated": bool(truncated[i]),
                    "episode": {"r": float(info["episode_return"][i]), "l": int(info["episode_length"][i]),
                                "t": t},
                    "is_success": bool(info["success"][i]),
                    "success": bool(info["success"][i]), "gates_passed": int(info["gates_passed"][i]),
                    "lap_time": float(info["lap_time"][i]),
                }
        return obs.astype(np.float32), reward.astype(np.float32), dones, infos

    def close(self) -> None:
        self.env.close()

    def render(self, mode: str | None = None) -> np.ndarray | None:
        return self.env.render()

    def get_images(self) -> Sequence[np.ndarray | None]:
        return [self.env.render()]

    # ---------------------------------------------------------------- attribute plumbing (one shared world)
    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        value = getattr(self.env, attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        setattr(self.env, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
        result = getattr(self.env, method_name)(*method_args, **method_kwargs)
        return [result for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]
