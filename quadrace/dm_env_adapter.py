"""A ``dm_env.Environment`` over one drone of the world (DeepMind's RL interface; dm_env ships with dm-control).

    env = QuadRaceDmEnv(track="circle")          # any QuadRaceEnv keyword (model, drone, config)
    ts = env.reset()                              # TimeStep(FIRST, reward None, discount None, observation)
    ts = env.step(np.zeros(4))                    # hover; MID, or LAST: discount 0 when the task terminated
                                                  # (crash / finished), 1 when the time limit truncated it

After a LAST step the next ``step`` starts a new episode (dm_env's contract). Observation: float32 (obs_dim,)
as in ``quadrace.env``; action (4,) float32: ``action_space="normalized"`` (default) [-1, 1]^4 with 0 = hover and
+-1 = the physical bounds (``quadrace.action_map``), ``"physical"`` [c (m/s^2), wx, wy, wz (rad/s)] bounded by the
drone's limits. The spec is the wrapped gymnasium env's action space (non-finite or out-of-range actions are
handled by the env as documented there).
"""

from __future__ import annotations

import dm_env
import numpy as np
from dm_env import specs

from quadrace.env import QuadRaceEnv


class QuadRaceDmEnv(dm_env.Environment):
    def __init__(self, seed: int | None = None, action_space: str = "normalized", **env_kwargs):
        self._env = QuadRaceEnv(action_space=action_space, **env_kwargs)
        self._seed = seed
        self._need_reset = True
        self._obs_spec = specs.Array((self._env.venv.obs_dim,), np.float32, name="observation")
        box = self._env.action_space  # the spec is what the wrapped env takes: its bounds, gymnasium's float32
        self._act_spec = specs.BoundedArray(box.shape, box.dtype, box.low.copy(), box.high.copy(), name="action")

    @property
    def gym_env(self) -> QuadRaceEnv:
        return self._env

    def reset(self) -> dm_env.TimeStep:
        obs, _ = self._env.reset(seed=self._seed)
        self._seed = None  # seed once; later episodes continue the same stream
        self._need_reset = False
        return dm_env.restart(np.asarray(obs, dtype=np.float32))

    def step(self, action) -> dm_env.TimeStep:
        if self._need_reset:
            return self.reset()
        obs, reward, terminated, truncated, _ = self._env.step(np.asarray(action, dtype=np.float64))
        obs = np.asarray(obs, dtype=np.float32)
        if terminated:
            self._need_reset = True
            return dm_env.termination(reward, obs)
        if truncated:
            self._need_reset = True
            return dm_env.truncation(reward, obs)
        return dm_env.transition(reward, obs)

    def observation_spec(self):
        return self._obs_spec

    def action_spec(self):
        return self._act_spec
