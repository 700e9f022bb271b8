"""Gymnasium registration, done by ``import quadrace`` (also ``import quadrace.registration``, or the
``module:id`` form below); then

    gymnasium.make("quadrace/Racing-v0", track="circle")           # one drone, quadrace.env.QuadRaceEnv
    gymnasium.make("quadrace/Hover-v0")                            # the hover task
    gymnasium.make_vec("quadrace/Racing-v0", num_envs=256)         # the batched world (QuadRaceVectorEnv)
    gymnasium.make("quadrace.registration:quadrace/Racing-v0")     # imports this module itself

Keyword arguments are the envs' own (track, model, drone, config; seed for the vector env). The action space is
the normalized one by default: Box [-1, 1]^4 float32, 0 = hover, +-1 = the physical bounds
(``quadrace.action_map``); ``action_space="physical"`` gives [c (m/s^2), wx, wy, wz (rad/s)] as the world steps it:

    gymnasium.make("quadrace/Hover-v0", action_space="physical")

Episodes end by the task's own termination and the track's time limit; ``spec.max_episode_steps`` is the
registered track's time limit in 50 Hz control steps (``gymnasium.make`` adds its TimeLimit at the same step,
``make_vec`` hands it to the vector env). Another ``track=`` with a longer time limit: pass ``max_episode_steps``
too (its time limit / 0.02 s), or ``-1`` for the track's own.

Imports nothing of quadrace (``import quadrace`` runs it: no import circle).
"""

from __future__ import annotations

import gymnasium as gym

# id -> (its track, the track's time limit in control steps: time_limit / control_dt, tests/test_registration.py)
IDS = {"quadrace/Racing-v0": ("circle", 750), "quadrace/Hover-v0": ("hover", 250)}


def register_envs() -> None:
    for env_id, (track, steps) in IDS.items():
        if env_id in gym.registry:
            continue
        gym.register(id=env_id, entry_point="quadrace.env:QuadRaceEnv",
                     vector_entry_point="quadrace.env:QuadRaceVectorEnv",
                     kwargs={"track": track, "action_space": "normalized"},  # outside learners: [-1, 1], 0 = hover
                     max_episode_steps=steps, disable_env_checker=False)


register_envs()
