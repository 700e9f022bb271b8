"""Building the env and the agent of a ``TrainConfig``, and loading a trained run: what evaluation, export and
studies need without the PPO trainer (``acmpc.ppo`` uses the same two functions)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from torch import nn

from acmpc.config import TrainConfig
from acmpc.policy import ActionScale, ActorCritic, MLPActor, MPCActor
from quadrace import ConfigError
from quadrace.env import EnvConfig, QuadRaceVectorEnv


def make_env(cfg: TrainConfig, num_envs: int | None = None, track: str | None = None, aero: str | None = None,
             seed: int | None = None, for_eval: bool = False,
             env_overrides: dict[str, Any] | None = None) -> QuadRaceVectorEnv:
    """The training env of ``cfg`` (its randomization profile, smoothness term); ``for_eval``: no curriculum and
    no randomization unless ``env_overrides`` asks for it (``acmpc.evaluate`` matrix cells)."""
    from quadrace.drone import load_drone
    from quadrace.randomization import load_profile

    kw: dict[str, Any] = {"start_cube": cfg.start_cube, "action_rate_penalty": cfg.action_rate_penalty,
                          "gate_start_prob": 0.0 if for_eval else cfg.gate_start_prob}
    if cfg.clearance_penalty > 0:  # else the paper's reward, as every run before the term existed
        kw["reward_weights"] = {"clearance": -cfg.clearance_penalty, "clearance_margin": cfg.clearance_margin}
    if cfg.rate_loop == "px4":
        from quadrace.rate_controller import PX4RateLoop

        kw["rate_loop"] = PX4RateLoop()
    model = aero or cfg.aero_model
    if cfg.randomize and not for_eval:
        profile = load_profile(cfg.randomize, load_drone(cfg.drone))
        if profile.model != model:
            raise ConfigError(f"randomization profile '{profile.name}' is for the {profile.model} model; train "
                              f"with --aero-model {profile.model} (config aero_model) to use it")
        kw |= profile.env_overrides()
    kw |= env_overrides or {}
    return QuadRaceVectorEnv(track or cfg.track, num_envs or cfg.drones, model, cfg.drone,
                             EnvConfig(**kw), seed=cfg.seed if seed is None else seed)


def make_agent(cfg: TrainConfig, env: QuadRaceVectorEnv) -> ActorCritic:
    scale = ActionScale.for_env(env)
    if cfg.agent == "acmlp":
        actor: nn.Module = MLPActor(env.obs_dim, cfg.hidden, cfg.action_squash)
    else:
        actor = MPCActor(env.obs_dim, env.drone, scale, cfg.horizon, cfg.mpc_model, cfg.cost, cfg.hidden,
                         cfg.q_min, cfg.q_max, cfg.p_max, cfg.mpc_max_iter, cfg.mpc_tol, cfg.action_squash,
                         dt=env.sim.control_dt, u_tol=cfg.mpc_u_tol, rate_map=cfg.mpc_rate_map)
    return ActorCritic(actor, env.obs_dim, cfg.hidden, cfg.log_std_init)


def load_run(run: str | Path):
    """(TrainConfig, ActorCritic in eval mode, RunningMeanStd) of a run folder's checkpoint (data-only load; wrong
    contents or NaN/inf weights are a ConfigError naming the file and the key)."""
    from acmpc.checkpoint import checkpoint_path, load_checkpoint
    from acmpc.checkpoint_contents import check_like, check_normalizer, check_policy
    from acmpc.normalizer import RunningMeanStd

    ckpt = load_checkpoint(run)
    src = str(checkpoint_path(run))
    check_policy(ckpt, src)
    cfg = TrainConfig.from_checkpoint(ckpt["config"], source=str(run))
    env = make_env(cfg, num_envs=1)
    agent = make_agent(cfg, env)
    check_like(ckpt["agent"], agent.state_dict(), "agent", src)  # the first missing or misshapen tensor named
    try:
        agent.load_state_dict(ckpt["agent"])
    except (RuntimeError, TypeError, ValueError, KeyError) as exc:
        raise ConfigError(f"{src}: checkpoint key 'agent' does not match its own config ({exc})") from None
    check_normalizer(ckpt["normalizer"], src, env.obs_dim)
    norm = RunningMeanStd((env.obs_dim,))
    norm.load_state_dict(ckpt["normalizer"])
    return cfg, agent.eval(), norm
