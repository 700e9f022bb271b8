"""What a training checkpoint holds and how a trainer is rebuilt from it (``acmpc.ppo.Trainer.save`` / resume)."""

from __future__ import annotations

from typing import Any

import torch

from acmpc import distributed
from acmpc.checkpoint import CHECKPOINT_NAME
from acmpc.checkpoint_contents import check_like, check_normalizer
from acmpc.checkpoint_selection import best_after_resume
from acmpc.run_folder import truncate_metrics
from acmpc.trainer_parts import TrainerParts
from quadrace import ConfigError


def rank_state(tr: TrainerParts) -> dict[str, Any]:
    """What only this rank knows: its drones, their warm starts, its sampling RNG."""
    return {"env_state": tr.env.get_state(), "obs": tr.obs, "u_prev": tr.u_prev,
            "torch_rng": torch.get_rng_state()}


def checkpoint_payload(tr: TrainerParts) -> dict[str, Any]:
    """The checkpoint of ``tr``: rank 0's drones at the top level (as one process writes it), the other ranks'
    in ``other_ranks`` (collective: every rank calls it)."""
    ranks = distributed.gather_objects(rank_state(tr), tr.ctx)
    payload = {
        "config": tr.cfg.to_dict(), "iteration": tr.iteration, "samples": tr.samples,
        "agent": tr.agent.state_dict(), "optimizer": tr.opt.state_dict(), "normalizer": tr.norm.state_dict(),
        **ranks[0], "mpc_failures": tr.mpc_failures,
        "mpc_unconverged": tr.mpc_unconverged, "best_lap": tr.best_lap, "selection_best": tr.best_selection,
        "obs_dim": tr.env.obs_dim, "track": tr.cfg.track, "agent_kind": tr.cfg.agent,
    }
    if tr.ctx.active:
        payload |= {"world_size": tr.ctx.world, "other_ranks": ranks[1:]}
    return payload


def restore_trainer(tr: TrainerParts, ckpt: dict[str, Any]) -> None:
    """Load a checkpoint into a freshly built ``tr``. Same rank count: every rank continues its own drones
    exactly; another one: networks, optimizer, normalizer and counters are kept, the episodes start afresh."""
    src = tr.out / CHECKPOINT_NAME
    if ckpt.get("policy_only"):
        raise ConfigError(f"{src}: a selected policy (RUN/best, acmpc/checkpoint_selection.py) holds the policy "
                          "only and does not resume; resume the run folder above it")
    if ckpt.get("track") != tr.cfg.track or ckpt.get("agent_kind") != tr.cfg.agent:
        raise ConfigError(f"{src}: checkpoint is for track {ckpt.get('track')!r} / agent "
                          f"{ckpt.get('agent_kind')!r}, not {tr.cfg.track!r} / {tr.cfg.agent!r}")
    check_normalizer(ckpt["normalizer"], str(src), tr.env.obs_dim)
    check_like(ckpt["agent"], tr.agent.state_dict(), "agent", str(src))
    same_ranks = int(ckpt.get("world_size", 1)) == tr.ctx.world
    st = None
    if same_ranks:  # each rank continues its own drones exactly: its state must fit this trainer's
        st = ckpt if tr.ctx.rank == 0 else ckpt["other_ranks"][tr.ctx.rank - 1]
        where = "" if tr.ctx.rank == 0 else f"other_ranks.{tr.ctx.rank - 1}."
        for key, template in rank_state(tr).items():
            if key not in st:
                raise ConfigError(f"{src}: checkpoint key '{where}{key}' is missing")
            check_like(st[key], template, where + key, str(src))
    try:
        tr.agent.load_state_dict(ckpt["agent"])
        tr.opt.load_state_dict(ckpt["optimizer"])
    except (RuntimeError, KeyError, ValueError, TypeError, IndexError) as exc:
        raise ConfigError(f"{src}: checkpoint does not match this agent ({exc})") from None
    tr.norm.load_state_dict(ckpt["normalizer"])
    tr.iteration, tr.samples = ckpt["iteration"], ckpt["samples"]
    if st is not None:
        try:
            tr.env.set_state(st["env_state"])
        except (KeyError, TypeError, ValueError, IndexError, AttributeError) as exc:
            raise ConfigError(f"{src}: checkpoint key 'env_state' does not fit this run's drones "
                              f"({type(exc).__name__}: {exc})") from None
        tr.obs, tr.u_prev = st["obs"], st["u_prev"]
        torch.set_rng_state(st["torch_rng"])
    else:  # another rank count: networks, optimizer, normalizer and counters kept; fresh episodes
        seed = tr.ctx.seed(tr.cfg.seed) + tr.iteration
        torch.manual_seed(seed)
        tr.obs, _ = tr.env.reset(seed=seed)
    tr.mpc_failures = ckpt.get("mpc_failures", 0)
    tr.mpc_unconverged = ckpt.get("mpc_unconverged", 0)
    tr.best_lap = ckpt.get("best_lap", float("nan"))
    tr.best_selection = best_after_resume(tr.out, ckpt.get("selection_best"))
    if tr.ctx.is_main:
        truncate_metrics(tr.out, tr.iteration)
