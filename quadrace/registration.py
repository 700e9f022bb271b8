"""Gymnasium registration: ``import quadrace.registration`` (or the ``module:id`` form below) and then

    gymnasium.make("quadrace/Racing-v0", track="circle")           # one drone, quadrace.env.QuadRaceEnv
    gymnasium.make("quadrace/Hover-v0")                            # the hover task
    gymnasium.make_vec("quadrace/Racing-v0", num_envs=256)         # the batched world (QuadRaceVectorEnv)
    gymnasium.make("quadrace.registration:quadrace/Racing-v0")     # imports this module itself

Keyword arguments are the envs' own (track, model, drone, config; seed for the vector env). Episodes end by the
task's own termination and the track's time limit (no extra TimeLimit wrapper).
"""

from __future__ import annotations

import gymnasium as gym

IDS = {"quadrace/Racing-v0": "circle", "quadrace/Hover-v0": "hover"}


def register_envs() -> None:
    for env_id, track in IDS.items():
        if env_id in gym.registry:
            continue
        gym.register(id=env_id, entry_point="quadrace.env:QuadRaceEnv",
                     vector_entry_point="quadrace.env:QuadRaceVectorEnv", kwargs={"track": track},
                     disable_env_checker=False)


register_envs()
