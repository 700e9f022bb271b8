"""What checkpointing (``acmpc.trainer_state``) and best-policy selection (``acmpc.checkpoint_selection``) read
and set on a trainer: the attributes of ``acmpc.ppo.Trainer`` they use, as a ``Protocol``, so those modules
depend on this description and not on the trainer that calls them."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

import torch

from acmpc.config import TrainConfig
from acmpc.distributed import DistContext
from acmpc.normalizer import RunningMeanStd
from acmpc.policy import ActorCritic
from quadrace.env import QuadRaceVectorEnv


class TrainerParts(Protocol):
    cfg: TrainConfig
    out: Path  # the run folder
    ctx: DistContext  # this process's rank
    env: QuadRaceVectorEnv  # this rank's drones
    agent: ActorCritic
    opt: torch.optim.Optimizer
    norm: RunningMeanStd
    iteration: int
    samples: int
    obs: Any  # the drones' current observations
    u_prev: Any  # the MPC's warm start (acmpc), else None
    mpc_failures: int
    mpc_unconverged: int
    best_lap: float  # s
    best_selection: dict[str, Any] | None
