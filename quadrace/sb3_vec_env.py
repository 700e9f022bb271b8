"""Stable-Baselines3 ``VecEnv`` over the batched world: ``QuadRaceSB3VecEnv(QuadRaceVectorEnv(...))``.

SB3 steps a ``VecEnv``; without this adapter a user wraps 100 single-drone envs in a ``DummyVecEnv`` (100 MuJoCo
worlds stepped in a Python loop). Here one batched ``QuadRaceVectorEnv`` (SAME_STEP autoreset, SB3's own
convention) runs every drone, and the adapter only translates: ``dones = terminated | truncated``,
``infos[i]["terminal_observation"]`` and ``infos[i]["TimeLimit.truncated"]`` for drones that ended, and
``infos[i]["episode"] = {"r", "l", "t"}`` as ``VecMonitor`` would write it (so SB3's ``ep_rew_mean`` logging
works without another wrapper), ``infos[i]["is_success"]`` (SB3's success rate), plus our ``success`` (the same
flag), ``gates_passed`` and ``lap_time``.
SB3's API needs one info dict per drone: building the list is the only per-drone Python work (empty dicts,
filled for the drones that ended).

Needs the optional ``stable-baselines3`` package (``pip install quadrace[sb3]``).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from quadrace import ConfigError
from quadrace.env import QuadRaceVectorEnv

try:
    from stable_baselines3.common.vec_env.base_vec_env import VecEnv
except ImportError:  # pragma: no cover - exercised by the message test only when SB3 is missing
    raise ImportError("quadrace.sb3_vec_env needs Stable-Baselines3: pip install 'quadrace[sb3]'") from None


class QuadRaceSB3VecEnv(VecEnv):
    """All drones of a :class:`QuadRaceVectorEnv` as one SB3 ``VecEnv`` (observations float32 (B, obs_dim))."""

    def __init__(self, env: QuadRaceVectorEnv):
        if env.metadata["autoreset_mode"].name != "SAME_STEP":
            raise ConfigError("QuadRaceSB3VecEnv needs the vector env's SAME_STEP autoreset (SB3's convention)")
        self.env = env
        self.render_mode = env.render_mode
        super().__init__(env.num_envs, env.single_observation_space, env.single_action_space)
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
        self._actions = np.asarray(actions)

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
