"""Deterministic evaluation of a trained run: one episode per drone, all drones flown together.

The deployed action is the policy mean (for AC-MPC: the MPC output itself, no exploration noise).
Starts are spread over the start cube by the env's reset distribution.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from acmpc.checkpoint import load_checkpoint
from acmpc.config import TrainConfig
from acmpc.normalizer import RunningMeanStd
from acmpc.policy import ActionScale, ActorCritic, shift_warm_start, state_size
from acmpc.ppo import make_agent, make_env
from quadrace import ConfigError
from quadrace.env import CRASH_NAMES
from quadrace.smoothness import command_smoothness
from quadrace.tasks import TASKS


def load_policy(run: str | Path) -> tuple[TrainConfig, ActorCritic, RunningMeanStd]:
    ckpt = load_checkpoint(run)
    cfg = TrainConfig.from_checkpoint(ckpt["config"], source=str(run))
    env = make_env(cfg, num_envs=1)
    agent = make_agent(cfg, env)
    try:
        agent.load_state_dict(ckpt["agent"])
    except RuntimeError as exc:
        raise ConfigError(f"{run}: checkpoint does not match its own config ({exc})") from None
    norm = RunningMeanStd((env.obs_dim,))
    norm.load_state_dict(ckpt["normalizer"])
    return cfg, agent.eval(), norm


def evaluate(run: str | Path, track: str | None = None, episodes: int = 64, aero: str | None = None,
             seed: int = 12345, plots: bool = True, record: int = 0) -> dict[str, Any]:
    """Load a run's checkpoint and evaluate it; plots go into the run folder. ``record``: see ``evaluate_agent``
    (the replays, when asked for, are in ``summary["replays"]``: pop them before writing JSON)."""
    cfg, agent, norm = load_policy(run)
    summary, traj, actions, env = evaluate_agent(cfg, agent, norm, track, episodes, aero, seed, record=record)
    summary["run"] = str(run)
    if plots:
        summary.update(_plots(Path(run), env, traj, actions, f"{Path(summary['track']).stem}_{summary['aero_model']}"))
    return summary


def matrix_cells(profile: Any) -> list[tuple[str, str, dict[str, Any]]]:
    """(name, aero model, EnvConfig overrides) of the transfer matrix: the same starts on nominal, realistic,
    realistic + 40 ms latency (the paper's test), and plants drawn from ``profile`` (one per episode)."""
    return [("nominal", "nominal", {}), ("realistic", "realistic", {}),
            ("realistic+40ms", "realistic", {"latency_range": (0.04, 0.04)}),
            (f"randomized:{profile.name}", profile.model, profile.env_overrides())]


def evaluate_matrix(run: str | Path, profile_name: str = "transfer", episodes: int = 64, seed: int = 12345,
                    out: str | Path | None = None) -> dict[str, Any]:
    """``quadrace eval RUN --matrix``: one table over ``matrix_cells``; writes ``eval_matrix.json`` / ``.png``
    (success and lap time per cell) into ``out`` (default: the run folder)."""
    from quadrace.drone import load_drone
    from quadrace.randomization import load_profile

    cfg, agent, norm = load_policy(run)
    profile = load_profile(profile_name, load_drone(cfg.drone))
    rows = []
    for name, model, overrides in matrix_cells(profile):
        summary, _, _, _ = evaluate_agent(cfg, agent, norm, None, episodes, model, seed, env_overrides=overrides)
        rows.append({"cell": name, **{k: summary[k] for k in (
            "aero_model", "success_rate", "lap_time_mean", "lap_time_std", "mean_speed", "gates_passed_mean",
            "crashes", "mpc_failures", "cmd_delta_mean", "rate_delta_mean", "rate_hf_rms")}})
    result = {"run": str(run), "profile": profile.name, "profile_ranges": profile.ranges, "episodes": episodes,
              "seed": seed, "cells": rows}
    folder = Path(out or run)
    folder.mkdir(parents=True, exist_ok=True)
    from acmpc.checkpoint import atomic_write_text

    atomic_write_text(folder / "eval_matrix.json", json.dumps(result, indent=1, default=_json_default))
    result["png"] = str(_matrix_plot(folder / "eval_matrix.png", rows, str(run)))
    return result


def _json_default(v: Any) -> Any:
    return float(v) if isinstance(v, (np.floating, np.integer)) else str(v)


def _matrix_plot(path: Path, rows: list[dict[str, Any]], title: str) -> Path:
    import matplotlib.pyplot as plt

    names = [r["cell"] for r in rows]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.5))
    a.bar(names, [100 * r["success_rate"] for r in rows], color="tab:blue")
    a.set_ylabel("success (%)")
    a.set_ylim(0, 105)
    b.bar(names, [r["lap_time_mean"] or 0.0 for r in rows], color="tab:orange")
    b.set_ylabel("lap time (s)")
    for ax in (a, b):
        ax.tick_params(axis="x", rotation=20)
    fig.suptitle(f"transfer matrix: {title}")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def format_matrix(result: dict[str, Any]) -> str:
    lines = [f"transfer matrix of {result['run']} ({result['episodes']} starts per cell, profile "
             f"'{result['profile']}': {result['profile_ranges']})",
             f"  {'cell':<24} {'success':>8} {'lap (s)':>12} {'speed':>7} {'gates':>6} {'d-rate':>7} {'hf-rate':>8}"]
    for r in result["cells"]:
        lap = f"{r['lap_time_mean']:.2f}+-{r['lap_time_std']:.2f}" if r["lap_time_mean"] is not None else "-"
        lines.append(f"  {r['cell']:<24} {100 * r['success_rate']:>7.1f}% {lap:>12} {r['mean_speed']:>7.2f} "
                     f"{r['gates_passed_mean']:>6.2f} {r['rate_delta_mean']:>7.3f} {r['rate_hf_rms']:>8.3f}")
    lines.append("  d-rate: mean |change of the rate command| per step (rad/s); hf-rate: RMS of the rate commands "
                 "above 5 Hz (rad/s)")
    lines.append(f"  written: {result.get('png', '')} and eval_matrix.json")
    return "\n".join(lines)


@torch.no_grad()
def evaluate_agent(cfg: TrainConfig, agent: ActorCritic, norm: RunningMeanStd, track: str | None = None,
                   episodes: int = 64, aero: str | None = None, seed: int = 12345,
                   env_overrides: dict[str, Any] | None = None, record: int = 0):
    """Fly one deterministic episode per drone. Returns (summary, trajectories (T, E, 3), actions (T, E, 4), env).
    ``env_overrides``: ``EnvConfig`` fields of this evaluation (e.g. randomization ranges, latency).
    ``record``: keep the full states of the first ``record`` episodes as ``quadrace.render.Replay``s in
    ``summary["replays"]`` (for videos)."""
    track_name = track or cfg.track
    env = make_env(cfg, num_envs=episodes, track=track_name, aero=aero, seed=seed, for_eval=True,
                   env_overrides=env_overrides)
    if env.obs_dim != norm.mean.shape[0]:
        raise ConfigError(f"track '{track_name}' has observation size {env.obs_dim}, the policy was trained "
                          f"with {norm.mean.shape[0]} (task {cfg.track})")
    obs, _ = env.reset(seed=seed)
    scale = ActionScale.for_env(env)
    is_mpc = cfg.agent == "acmpc"
    nx = state_size(agent.actor)
    u_prev = agent.actor.hover_u(episodes) if is_mpc else None
    active = np.ones(episodes, dtype=bool)
    result = {k: np.zeros(episodes) for k in ("return", "length", "success", "gates", "crash")}
    final_p, final_v = np.zeros((episodes, 3)), np.zeros((episodes, 3))
    traj, thrust, mpc_fail, rec = [], [], 0, []
    for _ in range(env.max_steps + 1):
        obs_n = norm.normalize(obs) if cfg.normalize_obs else obs
        out = agent.actor(torch.as_tensor(obs_n), torch.as_tensor(env.mpc_state()[:, :nx], dtype=torch.float32),
                          u_prev)
        action = scale.to_physical(out.mean.numpy())
        if is_mpc:
            mpc_fail += int(out.failed[torch.as_tensor(active)].sum())
            u_prev = shift_warm_start(out.u)
        traj.append(np.where(active[:, None], env.sim.qpos[:, :3], np.nan))
        thrust.append(np.where(active[:, None], action, np.nan))
        if record:
            rec.append((env.sim.qpos[:record, 3:7].copy(), env.sim.qvel[:record, :3].copy(),
                        env.gate_idx[:record].copy()))
        obs, _, term, trunc, info = env.step(action)
        done = (term | trunc) & active
        if np.any(done):
            for key, src in (("return", "episode_return"), ("length", "episode_length"), ("success", "success"),
                             ("gates", "gates_passed"), ("crash", "crash_reason")):
                result[key][done] = info[src][done]
            final_p[done], final_v[done] = info["final_pos"][done], info["final_vel"][done]
            active &= ~done
        if not active.any():
            break
    traj_a, thrust_a = np.array(traj), np.array(thrust)
    success = result["success"].astype(bool)
    lap = result["length"][success] * env.sim.control_dt
    path_len = np.nansum(np.linalg.norm(np.diff(traj_a, axis=0), axis=-1), axis=0)
    speed = path_len / np.maximum(result["length"] * env.sim.control_dt, 1e-9)
    crashes = {CRASH_NAMES[int(c)]: int(np.sum(result["crash"] == c)) for c in np.unique(result["crash"]) if c > 0}
    summary: dict[str, Any] = {
        "run": None, "track": track_name, "task": env.task.name, "aero_model": aero or cfg.aero_model,
        "agent": cfg.agent,
        "episodes": episodes, "success_rate": float(success.mean()),
        "lap_time_mean": float(lap.mean()) if lap.size else None,
        "lap_time_std": float(lap.std()) if lap.size else None,
        "mean_speed": float(speed.mean()), "gates_passed_mean": float(result["gates"].mean()),
        "return_mean": float(result["return"].mean()), "crashes": crashes, "mpc_failures": mpc_fail,
    }
    summary.update(env.task.eval_metrics(final_p, final_v, result["crash"]))
    summary.update(command_smoothness(thrust_a, env.sim.control_dt))
    if record:
        summary["replays"] = _replays(rec, traj_a, thrust_a, result, env, min(record, episodes))
    return summary, traj_a, thrust_a, env


def _replays(rec, traj: np.ndarray, actions: np.ndarray, result: dict[str, np.ndarray], env, k: int) -> list:
    from quadrace.render import Replay

    out = []
    q, v, gate = (np.array([r[i] for r in rec]) for i in range(3))
    for e in range(k):
        n = int(np.isfinite(traj[:, e, 0]).sum())
        ok = bool(result["success"][e])
        crash = CRASH_NAMES.get(int(result["crash"][e])) if result["crash"][e] > 0 else None
        out.append(Replay(np.arange(n) * env.sim.control_dt, traj[:n, e], q[:n, e], v[:n, e], actions[:n, e],
                          gate[:n, e], label=f"episode {e}", crash=crash,
                          lap_time=float(result["length"][e] * env.sim.control_dt) if ok else None))
    return out


def _plots(run: Path, env, traj: np.ndarray, actions: np.ndarray, tag: str) -> dict[str, str]:
    import matplotlib.pyplot as plt

    from quadrace.track_plot import plot_track

    top = plot_track(env.track, run / f"eval_{tag}_trajectories.png",
                     [traj[:, i] for i in range(min(traj.shape[1], 16))])
    t = np.arange(actions.shape[0]) * env.sim.control_dt
    fig, axes = plt.subplots(4, 1, figsize=(9, 8), sharex=True)
    labels = ["c (m/s^2)", "wx (rad/s)", "wy (rad/s)", "wz (rad/s)"]
    for k, ax in enumerate(axes):
        ax.plot(t, actions[:, : min(actions.shape[1], 8), k], lw=0.8)
        ax.axhline(env.action_high[k], color="k", ls="--", lw=0.5)
        ax.axhline(env.action_low[k], color="k", ls="--", lw=0.5)
        ax.set_ylabel(labels[k])
    axes[-1].set_xlabel("t (s)")
    fig.suptitle("commanded collective thrust and body rates (first 8 episodes)")
    cmd = run / f"eval_{tag}_commands.png"
    fig.savefig(cmd, dpi=90)
    plt.close(fig)
    return {"trajectory_png": str(top), "commands_png": str(cmd)}


def format_summary(s: dict[str, Any]) -> str:
    lines = [f"eval of {s['run']} ({s['agent']}) on '{s['track']}' [{s['aero_model']}], {s['episodes']} episodes"]
    lines.append(f"  success rate   {100 * s['success_rate']:.1f} %")
    task = TASKS[s.get("task", "racing")]
    if s["lap_time_mean"] is not None and task.shows_lap_time:
        lines.append(f"  lap time       {s['lap_time_mean']:.2f} +- {s['lap_time_std']:.2f} s")
    lines.append(f"  mean speed     {s['mean_speed']:.2f} m/s")
    lines.append(f"  gates passed   {s['gates_passed_mean']:.2f}")
    lines.append(f"  return         {s['return_mean']:.2f}")
    lines += task.format_metrics(s)
    if "rate_hf_rms" in s:
        lines.append(f"  smoothness     |d rate| {s['rate_delta_mean']:.3f} rad/s per step, |d c| "
                     f"{s['cmd_delta_mean']:.3f} m/s^2 per step, rates above 5 Hz {s['rate_hf_rms']:.3f} rad/s RMS")
    lines.append(f"  crashes        {s['crashes'] or 'none'}")
    lines.append(f"  MPC failures   {s['mpc_failures']}")
    for k in ("trajectory_png", "commands_png"):
        if k in s:
            lines.append(f"  {k:<14} {s[k]}")
    return "\n".join(lines)


def config_with_overrides(base: TrainConfig, **overrides: Any) -> TrainConfig:
    clean = {k: v for k, v in overrides.items() if v is not None}
    return dataclasses.replace(base, **clean).validate()
