"""Deterministic evaluation of a trained run: one episode per drone, all drones flown together.

The deployed action is the policy mean (for AC-MPC: the MPC output itself, no exploration noise).
Starts are spread over the start cube by the env's reset distribution.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np

from acmpc.build import load_run, make_env
from acmpc.config import TrainConfig
from acmpc.normalizer import RunningMeanStd
from acmpc.policy import ActorCritic
from quadrace import ConfigError
from quadrace.atomic import save_figure
from quadrace.env import CRASH_NAMES
from quadrace.smoothness import command_smoothness
from quadrace.tasks import TASKS


def evaluate(run: str | Path, track: str | None = None, episodes: int = 64, aero: str | None = None,
             seed: int = 12345, plots: bool = True, record: int = 0) -> dict[str, Any]:
    """Load a run's checkpoint and evaluate it; plots go into the run folder. ``record``: see ``evaluate_agent``
    (the replays, when asked for, are in ``summary["replays"]``: pop them before writing JSON)."""
    cfg, agent, norm = load_run(run)
    summary, traj, actions, env = evaluate_agent(cfg, agent, norm, track, episodes, aero, seed, record=record)
    summary["run"] = str(run)
    if plots:
        summary.update(_plots(Path(run), env, traj, actions, f"{Path(summary['track']).stem}_{summary['aero_model']}"))
    return summary


def evaluate_agent(cfg: TrainConfig, agent: ActorCritic, norm: RunningMeanStd, track: str | None = None,
                   episodes: int = 64, aero: str | None = None, seed: int = 12345,
                   env_overrides: dict[str, Any] | None = None, record: int = 0):
    """Fly one deterministic episode per drone. Returns (summary, trajectories (T, E, 3), actions (T, E, 4), env).
    ``env_overrides``: ``EnvConfig`` fields of this evaluation (e.g. randomization ranges, latency).
    ``record``: keep the full states of the first ``record`` episodes as ``quadrace.render.Replay``s in
    ``summary["replays"]`` (for videos)."""
    from acmpc.controllers import PolicyController

    track_name = track or cfg.track
    env = make_env(cfg, num_envs=episodes, track=track_name, aero=aero, seed=seed, for_eval=True,
                   env_overrides=env_overrides)
    if env.obs_dim != norm.mean.shape[0]:
        raise ConfigError(f"track '{track_name}' has observation size {env.obs_dim}, the policy was trained "
                          f"with {norm.mean.shape[0]} (task {cfg.track})")
    batch = fly_episodes(env, PolicyController(cfg, agent, norm), seed, record=record)
    summary = summarize([batch], env, cfg.agent, track_name, aero or cfg.aero_model)
    if record:
        summary["replays"] = _replays(batch.rec, batch.traj, batch.actions, batch.result, env,
                                      min(record, episodes))
    return summary, batch.traj, batch.actions, env


@dataclasses.dataclass
class EpisodeBatch:
    """What ``fly_episodes`` saw: per-episode arrays ``result`` (E,) (return, length, success, gates, crash),
    final_p / final_v (E, 3), traj (T, E, 3) positions and actions (T, E, 4) (NaN once an episode ended), starts
    (E, 13) the initial states [p, q, v, omega], failures (solver failures), rec (render records)."""

    result: dict[str, np.ndarray]
    final_p: np.ndarray
    final_v: np.ndarray
    traj: np.ndarray
    actions: np.ndarray
    starts: np.ndarray
    failures: int
    rec: list
    act_seconds: float = 0.0  # wall time inside controller.act
    steps: int = 0  # control steps flown


EVAL_DISCOUNT = float(TrainConfig.gamma)  # the discounted return an evaluation reports: the trainer's default gamma


def fly_episodes(env, controller, seed: int, record: int = 0, starts: np.ndarray | None = None) -> EpisodeBatch:
    """The one evaluation loop: reset ``env`` (``seed``; ``starts`` (E, 13) overrides the drawn initial states),
    fly ``controller`` (a ``quadrace.controller.Controller``: ``acmpc.controllers``, an export, an SB3 model) on
    the env's ``ControlStates`` until every drone's episode has ended (no autoreset counted). ``result`` also holds
    each episode's return discounted by ``EVAL_DISCOUNT`` from its start (what PPO maximizes)."""
    from quadrace.controller import ControlStates, ControlWorld, check_controller

    E = env.num_envs
    env.reset(seed=seed)
    if starts is not None:
        env.place(starts)
    x_start = env.mpc_state().copy()
    world = ControlWorld.of_env(env)
    check_controller(controller, world)
    controller.reset(world, E)
    active = np.ones(E, dtype=bool)
    result = {k: np.zeros(E) for k in ("return", "length", "success", "gates", "crash", "discounted_return")}
    discount = np.ones(E)
    final_p, final_v = np.zeros((E, 3)), np.zeros((E, 3))
    traj, cmds, rec = [], [], []
    act_s, steps = 0.0, 0
    for _ in range(env.max_steps + 1):
        states = ControlStates.of_env(env)
        t0 = time.perf_counter()
        action = controller.act(states, active)
        act_s += time.perf_counter() - t0
        steps += 1
        traj.append(np.where(active[:, None], env.sim.qpos[:, :3], np.nan))
        cmds.append(np.where(active[:, None], action, np.nan))
        if record:
            rec.append((env.sim.qpos[:record, 3:7].copy(), env.sim.qvel[:record, :3].copy(),
                        env.gate_idx[:record].copy()))
        _, reward, term, trunc, info = env.step(action)
        result["discounted_return"] += np.where(active, discount * reward, 0.0)
        discount *= EVAL_DISCOUNT
        done = (term | trunc) & active
        if np.any(done):
            for key, src in (("return", "episode_return"), ("length", "episode_length"), ("success", "success"),
                             ("gates", "gates_passed"), ("crash", "crash_reason")):
                result[key][done] = info[src][done]
            final_p[done], final_v[done] = info["final_pos"][done], info["final_vel"][done]
            active &= ~done
        if not active.any():
            break
    return EpisodeBatch(result, final_p, final_v, np.array(traj), np.array(cmds), x_start, controller.failures, rec,
                        act_s, steps)


@dataclasses.dataclass
class ControllerSetup:
    """A controller and the world it flies in: ``env(n, seed)`` builds n drones of it."""

    controller: Any
    cfg: Any  # the run's TrainConfig, or None for a model-based controller
    track: str
    model: str
    drone: str
    overrides: dict[str, Any]

    def env(self, n: int, seed: int):
        from quadrace.env import EnvConfig, QuadRaceVectorEnv

        if self.cfg is not None:
            return make_env(self.cfg, num_envs=n, track=self.track, aero=self.model, seed=seed, for_eval=True,
                            env_overrides=self.overrides)
        return QuadRaceVectorEnv(self.track, n, self.model, self.drone, EnvConfig(**self.overrides), seed=seed)


def start_cube_overrides(env_overrides: dict[str, Any] | None, start_cube: float | None) -> dict[str, Any]:
    """A copy of ``env_overrides`` with the start-position cube side (m) set when given (checked >= 0)."""
    overrides = dict(env_overrides or {})
    if start_cube is not None:
        if not start_cube >= 0:
            raise ConfigError(f"start cube must be >= 0 m, got {start_cube}")
        overrides["start_cube"] = float(start_cube)
    return overrides


def controller_setup(name: str, *, run=None, reference=None, track: str | None = None, aero: str | None = None,
                     start_cube: float | None = None, env_overrides: dict[str, Any] | None = None, tracking=None,
                     l1=None) -> ControllerSetup:
    """Build controller ``name`` (``acmpc.controller_registry.build_controller``) and say where it flies: a run's
    own track and model (or ``track`` / ``aero``), a reference's track on the nominal model."""
    from acmpc.controller_registry import build_controller

    controller, cfg = build_controller(name, run=run, reference=reference, settings=tracking, l1=l1)
    overrides = start_cube_overrides(env_overrides, start_cube)
    if cfg is None:
        meta = controller.ref.meta
        return ControllerSetup(controller, None, track or meta.get("track"), aero or "nominal",
                               meta.get("drone", "4s"), overrides)
    return ControllerSetup(controller, cfg, track or cfg.track, aero or cfg.aero_model, cfg.drone, overrides)


def evaluate_controller(name: str, *, run: str | Path | None = None, reference: str | Path | None = None,
                        track: str | None = None, episodes: int = 64, aero: str | None = None, seed: int = 12345,
                        start_cube: float | None = None, env_overrides: dict[str, Any] | None = None,
                        chunk: int = 1024, out: str | Path | None = None, plots: bool = True,
                        progress: bool = False, tracking=None, l1=None, ctx=None,
                        setup: ControllerSetup | None = None) -> dict[str, Any] | None:
    """``quadrace eval --controller NAME``: any controller of ``acmpc.controllers`` on the same starts, world and
    metrics. Episodes are flown in chunks of ``chunk`` drones (chunk k uses seed + k), so 10,000 rollouts fit
    in memory; learned controllers come from ``run``, model-based ones from ``reference``. ``start_cube`` (m)
    overrides the start-position cube (the paper's out-of-distribution test: 3 m). Plots go into ``out``.

    ``ctx`` (``acmpc.distributed.DistContext`` of a torchrun job, ``quadrace eval --nproc N``): rank r flies
    chunks r, r + N, ...; rank 0 gathers them in chunk order and returns the same summary as one process (the
    chunks' seeds do not depend on who flies them); the other ranks return None. ``setup``: a controller built
    elsewhere (``hil.policy_rollout.exported_setup``: an exported / shipped policy) instead of ``name``'s."""
    from acmpc.distributed import DistContext, gather_objects

    ctx = ctx or DistContext()
    if episodes < 1 or chunk < 1:
        raise ConfigError(f"episodes and chunk must be >= 1, got {episodes}, {chunk}")
    if setup is None:
        setup = controller_setup(name, run=run, reference=reference, track=track, aero=aero, start_cube=start_cube,
                                 env_overrides=env_overrides, tracking=tracking, l1=l1)
    controller, track_name, model, overrides = setup.controller, setup.track, setup.model, setup.overrides

    def build(n: int, k: int):
        return setup.env(n, seed + k)

    sizes = [min(chunk, episodes - i) for i in range(0, episodes, chunk)]
    mine = list(range(ctx.rank, len(sizes), ctx.world))
    flown, env = [], None
    bar = None
    if progress and ctx.is_main:
        from tqdm import tqdm

        bar = tqdm(total=sum(sizes[k] for k in mine), unit="ep", desc=f"eval {name}")
    t0 = time.perf_counter()
    for k in mine:
        env = build(sizes[k], k)
        flown.append((k, fly_episodes(env, controller, seed + k)))
        if bar is not None:
            bar.update(sizes[k])
    if bar is not None:
        bar.close()
    if ctx.active:
        flown = [item for part in gather_objects(flown, ctx) for item in part]
        if not ctx.is_main:
            return None
    batches = [b for _, b in sorted(flown, key=lambda kb: kb[0])]
    env = env if env is not None else build(1, 0)  # rank 0 flew no chunk (fewer chunks than ranks)
    summary = summarize(batches, env, name, track_name, model)
    summary.update({"run": str(run) if run is not None else None, "controller": name,
                    "reference": str(reference) if reference is not None else None,
                    "start_cube": overrides.get("start_cube", env.cfg.start_cube), "seed": seed,
                    "wall_s": time.perf_counter() - t0, "chunk": chunk, "ranks": ctx.world})
    described = dict(controller.describe()) if hasattr(controller, "describe") else {}
    summary["run"] = summary["run"] or described.pop("run", None)
    summary.update(described)
    folder = Path(out) if out is not None else (Path(run) if run is not None else None)
    if plots and folder is not None:
        folder.mkdir(parents=True, exist_ok=True)
        b = batches[0]
        summary.update(_plots(folder, env, b.traj, b.actions, f"{Path(track_name).stem}_{model}_{name}"))
    return summary


def _pad_time(arrays: list[np.ndarray]) -> np.ndarray:
    """Concatenate (T_i, E_i, k) arrays along episodes, NaN-padding the shorter time axes."""
    T = max(a.shape[0] for a in arrays)
    return np.concatenate([np.pad(a, ((0, T - a.shape[0]), (0, 0), (0, 0)), constant_values=np.nan)
                           for a in arrays], axis=1)


def summarize(batches: list[EpisodeBatch], env, agent: str, track_name: str, aero: str) -> dict[str, Any]:
    """One summary over the episodes of all ``batches`` (chunks of one evaluation, same env settings)."""
    result = {k: np.concatenate([b.result[k] for b in batches]) for k in batches[0].result}
    final_p = np.concatenate([b.final_p for b in batches])
    final_v = np.concatenate([b.final_v for b in batches])
    traj_a = batches[0].traj if len(batches) == 1 else _pad_time([b.traj for b in batches])
    thrust_a = batches[0].actions if len(batches) == 1 else _pad_time([b.actions for b in batches])
    dt = env.sim.control_dt
    success = result["success"].astype(bool)
    lap = result["length"][success] * dt
    path_len = np.nansum(np.linalg.norm(np.diff(traj_a, axis=0), axis=-1), axis=0)
    speed = path_len / np.maximum(result["length"] * dt, 1e-9)
    crashes = {CRASH_NAMES[int(c)]: int(np.sum(result["crash"] == c)) for c in np.unique(result["crash"]) if c > 0}
    summary: dict[str, Any] = {
        "run": None, "track": track_name, "task": env.task.name, "aero_model": aero, "agent": agent,
        "episodes": int(success.shape[0]), "success_rate": float(success.mean()),
        "lap_time_mean": float(lap.mean()) if lap.size else None,
        "lap_time_std": float(lap.std()) if lap.size else None,
        "mean_speed": float(speed.mean()), "gates_passed_mean": float(result["gates"].mean()),
        "return_mean": float(result["return"].mean()),
        "discounted_return_mean": float(result["discounted_return"].mean()), "discount": EVAL_DISCOUNT,
        "crashes": crashes,
        "mpc_failures": int(sum(b.failures for b in batches)),
        "controller_ms_per_step": 1e3 * sum(b.act_seconds for b in batches) / max(sum(b.steps for b in batches), 1),
        "batch_size": int(batches[0].result["success"].shape[0]),
    }
    summary.update(env.task.eval_metrics(final_p, final_v, result["crash"]))
    summary.update(command_smoothness(thrust_a, dt))
    return summary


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
    save_figure(fig, cmd, dpi=90)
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
    lines.append(f"  return         {s['return_mean']:.2f}" + (
        f" (discounted, gamma {s['discount']:g}: {s['discounted_return_mean']:.2f})" if "discount" in s else ""))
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
