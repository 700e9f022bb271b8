"""Tasks: reward, observation, termination and success as pure batched functions of states and a track.

``TASKS`` maps a track file's ``task:`` field to its ``Task`` class (``quadrace.tasks.base``); ``make_task``
builds the task of a track. Adding a task: one module here and one line in ``TASKS``.
"""

from __future__ import annotations

from quadrace.tasks.base import StepResult, Task
from quadrace.tasks.hover import HoverTask
from quadrace.tasks.racing import RacingTask

TASKS: dict[str, type] = {"racing": RacingTask, "hover": HoverTask}


def make_task(track) -> Task:
    """The ``Task`` of a ``Track`` (by ``track.task``)."""
    return TASKS[track.task](track)


__all__ = ["TASKS", "StepResult", "Task", "make_task", "HoverTask", "RacingTask"]
