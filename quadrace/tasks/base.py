"""The ``Task`` contract: everything task-specific between the world (``quadrace.sim``) and the learner.

A task is built from a ``Track`` and holds no simulator: its methods are pure, batched numpy functions of
states. Every drone carries one integer ``stage`` (racing: the absolute index of the target gate, laps
included; hover: always 0) and the ``start_stage`` it was reset to (> 0 = a curriculum start, not a real
episode). The same methods serve the env (``quadrace.env``), MPVE on MPC predictions (``acmpc.mpve``),
evaluation (``acmpc.evaluate``) and the flight runtime (``hil.runtime``).

Shapes: B drones; positions p, velocities v, body rates omega (B, 3) in world / body FLU (docs/conventions.md);
R (B, 3, 3) body->world. A new task is one module with a class implementing this protocol plus one line in
``quadrace.tasks.TASKS``; ``tests/test_tasks.py`` builds, steps and evaluates every registered task.

Rewards are tables of named terms: ``step`` returns each term's (B,) array next to their sum, and the weights are
a frozen ``RewardWeights`` dataclass the task holds (its defaults are the task's reward; ``EnvConfig.reward_weights``
changes some of them by name). A crash step's reward is the crash term alone: the other terms are 0 there.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol

import numpy as np

from quadrace import ConfigError
from quadrace.track_geometry import Track


@dataclass(frozen=True)
class RewardWeights:
    """Base of a task's reward weights: every field a finite float, named after what it weighs."""

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(f"reward weight '{f.name}' ({type(self).__name__}) must be a finite number, "
                                  f"got {v!r}")
            object.__setattr__(self, f.name, float(v))  # ints from YAML: one type for the arithmetic

    @classmethod
    def build(cls, weights: RewardWeights | Mapping[str, float] | None, task: str) -> RewardWeights:
        """``weights``: None (the defaults), an instance of ``cls``, or a mapping {name: value} that changes some
        defaults. ConfigError names an unknown weight (with the known ones) or a wrong type of object."""
        if weights is None:
            return cls()
        if isinstance(weights, cls):
            return weights
        if not isinstance(weights, Mapping):
            raise ConfigError(f"reward_weights of the {task} task must be a mapping {{name: number}} or a "
                              f"{cls.__name__}, got {type(weights).__name__}")
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(weights) - set(names), key=str)
        if unknown:
            raise ConfigError(f"reward_weights: unknown weight {unknown[0]!r} for the {task} task "
                              f"(known: {', '.join(names)})")
        return cls(**weights)


@dataclass
class StepResult:
    reward: np.ndarray  # (B,) reward of this step (crash reward already applied)
    stage: np.ndarray  # (B,) int64, the stage after this step
    finished: np.ndarray  # (B,) bool, the task is complete (terminates the episode)
    terms: dict[str, np.ndarray]  # name -> (B,) float64, one entry per ``Task.reward_terms``; they sum to ``reward``


class Task(Protocol):
    name: ClassVar[str]
    obs_dim: ClassVar[int]
    reward_terms: ClassVar[tuple[str, ...]]  # names of the terms ``step`` returns, in summation order
    weights: RewardWeights  # this task's reward weights
    crash_reward: float  # = weights.crash: a crash step's reward
    shows_lap_time: ClassVar[bool]  # eval prints lap times (racing) or not (hover)
    default_track: ClassVar[str]  # a shipped track of this task (tests, examples)
    ends_by_time: ClassVar[bool]  # True: a flight's policy phase lasts the time limit (hover); False: until done
    track: Track

    def start_centre(self) -> np.ndarray:
        """(3,) m: centre of the start cube."""

    def start_tilt(self, cfg: Any) -> float:
        """rad: bound of the random start attitude for this task (from the env config)."""

    def curriculum_starts(self, rng: np.random.Generator, p: np.ndarray, v: np.ndarray,
                          prob: float) -> np.ndarray:
        """Start stages (k,) for k drones being reset; may move their p, v (k, 3) in place (curriculum)."""

    def observation(self, stage: np.ndarray, p: np.ndarray, R: np.ndarray, v: np.ndarray,
                    omega: np.ndarray) -> np.ndarray:
        """(B, obs_dim) float32."""

    def advance(self, stage: np.ndarray, p_prev: np.ndarray, p: np.ndarray) -> np.ndarray:
        """(B,) bool: did the step p_prev -> p complete the current stage (e.g. pass the target gate)?"""

    def step(self, stage: np.ndarray, start_stage: np.ndarray, p_prev: np.ndarray, p: np.ndarray, R: np.ndarray,
             v: np.ndarray, omega: np.ndarray, crashed: np.ndarray) -> StepResult:
        """Reward (with its terms), next stage and completion of one control step."""

    def success(self, done: np.ndarray, crashed: np.ndarray, finished: np.ndarray, start_stage: np.ndarray,
                p: np.ndarray, v: np.ndarray) -> np.ndarray:
        """(B,) bool: the episode that ends now counts as a success."""

    def progress(self, stage: np.ndarray, start_stage: np.ndarray) -> np.ndarray:
        """(B,) int: progress of the episode (racing: gates passed)."""

    def predicted(self, stage: np.ndarray, p: np.ndarray, R: np.ndarray, v: np.ndarray,
                  omega: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Along predicted trajectories p, v, omega (H+1, B, 3), R (H+1, B, 3, 3) from ``stage`` (B,):
        observations (H+1, B, obs_dim) and rewards (H, B) (no finish/crash terms)."""

    def eval_metrics(self, final_p: np.ndarray, final_v: np.ndarray, crash: np.ndarray) -> dict[str, float]:
        """Task-specific numbers of a deterministic evaluation (final states (E, 3), crash codes (E,))."""

    def format_metrics(self, summary: dict[str, Any]) -> list[str]:
        """Lines the eval summary prints for ``eval_metrics``."""

    def flight_metrics(self, positions: np.ndarray) -> dict[str, Any]:
        """Task-specific numbers of a flight's policy phase (positions (T, 3))."""
