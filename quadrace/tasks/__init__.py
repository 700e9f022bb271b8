"""Tasks: reward, observation, termination and success as pure batched functions of states and a track.

``TASKS`` maps a track file's ``task:`` field to its ``Task`` class (``quadrace.tasks.base``); ``make_task``
builds the task of a track. Adding a task: one module here and one line in ``TASKS``.
"""

from __future__ import annotations

from quadrace.tasks.base import RewardWeights, StepResult, Task
from quadrace.tasks.hover import HoverReward, HoverTask
from quadrace.tasks.racing import RacingReward, RacingTask

TASKS: dict[str, type] = {"racing": RacingTask, "hover": HoverTask}


def make_task(track, weights: RewardWeights | dict[str, float] | None = None) -> Task:
    """The ``Task`` of a ``Track`` (by ``track.task``); ``weights``: its reward weights (None: the task's defaults;
    a mapping {name: value} changes some of them, ``RewardWeights.build``)."""
    return TASKS[track.task](track, weights)


__all__ = ["TASKS", "RewardWeights", "StepResult", "Task", "make_task", "HoverReward", "HoverTask", "RacingReward",
           "RacingTask"]
