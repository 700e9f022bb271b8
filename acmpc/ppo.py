"""PPO for AC-MPC and AC-MLP, readable top to bottom (CleanRL style).

One iteration = ``n_steps`` control steps of all ``drones`` (rollout), then ``epochs`` passes of minibatch
updates of the clipped surrogate + value loss (+ MPVE), with the learning rate annealed linearly.

Run folder layout (``--out runs/NAME``)::

    config.yaml        the full TrainConfig (written atomically at start)
    checkpoint.pt      model, optimizer, normalizer, env + RNG states (written atomically every few iterations)
    metrics.jsonl      one JSON line per iteration
    tb/                TensorBoard scalars
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from acmpc.build import make_agent, make_env
from acmpc.checkpoint import CHECKPOINT_NAME, append_jsonl, load_checkpoint, save_checkpoint, save_config
from acmpc.config import TrainConfig
from acmpc.mpve import mpve_targets, predicted_obs_and_rewards
from acmpc.normalizer import RunningMeanStd
from acmpc.policy import ActionScale, shift_warm_start, state_size
from quadrace import ConfigError

ACTION_AXES = ("c", "wx", "wy", "wz")  # names of the 4 normalized action axes in logs


class TrainingDiverged(RuntimeError):
    """A loss or gradient became NaN/inf; the last good checkpoint is kept."""


# --------------------------------------------------------------------------------------------- pure pieces
def compute_gae(rewards: np.ndarray, values: np.ndarray, dones: np.ndarray, last_value: np.ndarray,
                gamma: float, lam: float) -> tuple[np.ndarray, np.ndarray]:
    """Generalized advantage estimation.

    rewards, values, dones (T, B): ``dones[t]`` = the episode ended at step t (terminated or truncated; truncated
    rewards already include gamma * V(final_obs)). last_value (B,) = V(obs after the last step).
    Returns advantages and returns (T, B).
    """
    T = rewards.shape[0]
    adv = np.zeros_like(rewards)
    last = np.zeros_like(last_value)
    for t in reversed(range(T)):  # a loop over time is inherent to GAE (T = 250), batched over drones
        next_value = last_value if t == T - 1 else values[t + 1]
        nonterminal = 1.0 - dones[t]
        delta = rewards[t] + gamma * next_value * nonterminal - values[t]
        last = delta + gamma * lam * nonterminal * last
        adv[t] = last
    return adv, adv + values


def ppo_policy_loss(logp_new: torch.Tensor, logp_old: torch.Tensor, adv: torch.Tensor, clip: float
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Clipped surrogate (to minimize), approx KL ((r - 1) - log r), clip fraction."""
    log_ratio = logp_new - logp_old
    ratio = log_ratio.exp()
    loss = torch.max(-adv * ratio, -adv * ratio.clamp(1.0 - clip, 1.0 + clip)).mean()
    with torch.no_grad():
        kl = ((ratio - 1.0) - log_ratio).mean()
        clipfrac = ((ratio - 1.0).abs() > clip).float().mean()
    return loss, kl, clipfrac


def value_loss(v_new: torch.Tensor, returns: torch.Tensor) -> torch.Tensor:
    return 0.5 * ((v_new - returns) ** 2).mean()


# --------------------------------------------------------------------------------------------- building
# make_env / make_agent live in acmpc.build (inference needs them without the trainer); imported above.


@dataclass
class Rollout:
    """Time-major buffers (T, B, ...) of one iteration."""

    obs: np.ndarray
    x0: np.ndarray
    actions: np.ndarray
    logp: np.ndarray
    values: np.ndarray
    rewards: np.ndarray
    dones: np.ndarray
    u_init: np.ndarray | None = None  # (T, N, B, nu) warm starts used in the rollout
    x_pred: np.ndarray | None = None  # (T, N, B, nx) MPC predictions (for MPVE)
    gate_idx: np.ndarray | None = None  # (T, B)
    omega0: np.ndarray | None = None  # (T, B, 3)


@dataclass
class EpisodeStats:
    returns: list[float] = field(default_factory=list)
    success: list[float] = field(default_factory=list)
    lap_times: list[float] = field(default_factory=list)
    gates: list[float] = field(default_factory=list)
    lengths: list[float] = field(default_factory=list)

    def add(self, info: dict[str, Any]) -> None:
        """Returns over all episodes; success, gates and lengths over real starts (not curriculum starts)."""
        self.returns += info["episode_return"][info["_episode"]].tolist()
        mask = info["_episode"] & (info["start_gate"] == 0)
        self.success += info["success"][mask].astype(float).tolist()
        self.gates += info["gates_passed"][mask].astype(float).tolist()
        self.lengths += info["episode_length"][mask].astype(float).tolist()
        self.lap_times += info["lap_time"][mask & info["success"]].tolist()

    def summary(self) -> dict[str, float]:
        def mean(x: list[float]) -> float:
            return float(np.mean(x)) if x else float("nan")

        return {"episodes": float(len(self.returns)), "return": mean(self.returns), "success_rate": mean(self.success),
                "lap_time": mean(self.lap_times), "gates_passed": mean(self.gates), "ep_length": mean(self.lengths)}


# --------------------------------------------------------------------------------------------- the trainer
RESUMABLE = ("iterations", "total_samples", "threads", "eval_episodes", "checkpoint_every")  # may change on resume


def resumed_config(saved: TrainConfig, changes: dict[str, Any], completed: int, source: str) -> TrainConfig:
    """The checkpoint's config with the allowed ``changes``; a change to anything that shaped the run so far
    (track, agent, network, drones, ...) is refused rather than silently ignored."""
    changes = dict(changes)
    if "total_samples" in changes and "iterations" not in changes:
        changes["iterations"] = None  # a sample budget replaces a stored iteration count
    fixed = {k: v for k, v in changes.items() if k not in RESUMABLE and getattr(saved, k) != v}
    if fixed:
        what = ", ".join(f"{k} ({getattr(saved, k)!r} -> {v!r})" for k, v in fixed.items())
        raise ConfigError(f"{source}: a resumed run cannot change {what}; only {', '.join(RESUMABLE)} may "
                          "change (start a new run for the others)")
    cfg = dataclasses.replace(saved, **{k: v for k, v in changes.items() if k in RESUMABLE}).validate()
    if cfg.num_iterations < completed:
        raise ConfigError(f"{source}: the run has completed {completed} iterations; asking for "
                          f"{cfg.num_iterations} would not continue it (give more, or evaluate it as it is)")
    return cfg


class Trainer:
    def __init__(self, cfg: TrainConfig, out: str | Path, resume: bool = False, quiet: bool = False,
                 changes: dict[str, Any] | None = None):
        """``resume``: continue the checkpoint in ``out``; ``changes`` = the settings asked for explicitly (the
        CLI's flags), checked by ``resumed_config`` (default: only ``cfg.iterations`` if set)."""
        self.out = Path(out)
        self.quiet = quiet
        ckpt = None
        if not resume and (self.out / CHECKPOINT_NAME).exists():
            raise ConfigError(f"run folder {self.out} already holds a checkpoint: continue it with "
                              f"`--resume {self.out}` or pick another --out")
        if not resume and any((self.out / name).exists() for name in ("metrics.jsonl", "tb")):
            raise ConfigError(f"run folder {self.out} holds logs of another run but no checkpoint (killed before "
                              "its first checkpoint?): remove it or pick another --out")
        self._remove_orphan_temps()
        if resume:
            ckpt = load_checkpoint(self.out)
            source = str(self.out / CHECKPOINT_NAME)
            saved = TrainConfig.from_checkpoint(ckpt["config"], source=source)
            if changes is None:
                changes = {"iterations": cfg.iterations} if cfg.iterations else {}
            cfg = resumed_config(saved, changes, int(ckpt["iteration"]), source)
        if cfg.init_log_std is None:  # store the agent's default explicitly, so the checkpoint says what was used
            cfg = dataclasses.replace(cfg, init_log_std=cfg.log_std_init)
        self.cfg = cfg.validate()
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        torch.manual_seed(cfg.seed)
        self.env = make_env(cfg)
        self.agent = make_agent(cfg, self.env)
        self.opt = torch.optim.Adam(self.agent.parameters(), lr=cfg.lr, eps=1e-5)
        self.norm = RunningMeanStd((self.env.obs_dim,))
        self.scale = ActionScale.for_env(self.env)
        self.is_mpc = cfg.agent == "acmpc"
        self.iteration, self.samples = 0, 0
        self.obs, _ = self.env.reset(seed=cfg.seed)
        self.u_prev = self.agent.actor.hover_u(cfg.drones) if self.is_mpc else None
        self.history: list[dict[str, float]] = []
        self.mpc_failures = 0
        self.mpc_unconverged = 0  # solves that ended at max_iter without meeting the solver's convergence test
        self.best_lap = float("nan")  # s, fastest successful training lap so far (real starts only)
        self._collapse_warned = False
        if ckpt is not None:
            self._restore(ckpt)
        self.out.mkdir(parents=True, exist_ok=True)
        save_config(self.out / "config.yaml", self.cfg.to_dict())
        self._tb = None

    # ---------------- checkpointing
    def _last_good(self) -> str:
        ck = self.out / CHECKPOINT_NAME
        if ck.exists():
            return f"The last good checkpoint is {ck} (resume with --resume {self.out})"
        return "No checkpoint was written yet (it diverged before the first one); nothing to resume"

    def _remove_orphan_temps(self) -> None:
        """Temp files of writes cut by a kill (``atomic_write_bytes`` renames only complete ones)."""
        if self.out.is_dir():
            for tmp in self.out.glob(".*.tmp"):
                tmp.unlink(missing_ok=True)

    def _payload(self) -> dict[str, Any]:
        return {
            "config": self.cfg.to_dict(), "iteration": self.iteration, "samples": self.samples,
            "agent": self.agent.state_dict(), "optimizer": self.opt.state_dict(), "normalizer": self.norm.state_dict(),
            "env_state": self.env.get_state(), "obs": self.obs, "u_prev": self.u_prev,
            "torch_rng": torch.get_rng_state(), "mpc_failures": self.mpc_failures,
            "mpc_unconverged": self.mpc_unconverged, "best_lap": self.best_lap,
            "obs_dim": self.env.obs_dim, "track": self.cfg.track, "agent_kind": self.cfg.agent,
        }

    def save(self) -> None:
        save_checkpoint(self.out / CHECKPOINT_NAME, self._payload())

    def _restore(self, ckpt: dict[str, Any]) -> None:
        src = self.out / CHECKPOINT_NAME
        if ckpt.get("track") != self.cfg.track or ckpt.get("agent_kind") != self.cfg.agent:
            raise ConfigError(f"{src}: checkpoint is for track {ckpt.get('track')!r} / agent "
                              f"{ckpt.get('agent_kind')!r}, not {self.cfg.track!r} / {self.cfg.agent!r}")
        try:
            self.agent.load_state_dict(ckpt["agent"])
            self.opt.load_state_dict(ckpt["optimizer"])
        except (RuntimeError, KeyError, ValueError) as exc:
            raise ConfigError(f"{src}: checkpoint does not match this agent ({exc})") from None
        self.norm.load_state_dict(ckpt["normalizer"])
        self.env.set_state(ckpt["env_state"])
        self.obs, self.u_prev = ckpt["obs"], ckpt["u_prev"]
        torch.set_rng_state(ckpt["torch_rng"])
        self.iteration, self.samples = ckpt["iteration"], ckpt["samples"]
        self.mpc_failures = ckpt.get("mpc_failures", 0)
        self.mpc_unconverged = ckpt.get("mpc_unconverged", 0)
        self.best_lap = ckpt.get("best_lap", float("nan"))
        self._truncate_metrics()

    def _truncate_metrics(self) -> None:
        """Drop metrics rows written after the checkpoint (a killed run logs up to checkpoint_every - 1 more),
        so the resumed run's log has each iteration once. Unparseable (cut) lines are dropped too."""
        import json

        from acmpc.checkpoint import atomic_write_text

        path = self.out / "metrics.jsonl"
        if not path.exists():
            return
        keep = []
        for line in path.read_text().splitlines():
            try:
                if json.loads(line)["iteration"] <= self.iteration:
                    keep.append(line)
            except (ValueError, KeyError):
                continue
        atomic_write_text(path, "".join(k + "\n" for k in keep))

    # ---------------- rollout
    def _policy_step(self, obs_n: np.ndarray, x0: np.ndarray):
        obs_t = torch.as_tensor(obs_n)
        x0_t = torch.as_tensor(x0, dtype=torch.float32)
        out = self.agent.actor(obs_t, x0_t, self.u_prev)
        return out, self.agent.value(obs_t)

    @torch.no_grad()
    def rollout(self) -> tuple[Rollout, EpisodeStats, float]:
        cfg, env = self.cfg, self.env
        T, B = cfg.n_steps, cfg.drones
        nx = state_size(self.agent.actor)
        buf = Rollout(
            obs=np.zeros((T, B, env.obs_dim), np.float32), x0=np.zeros((T, B, nx), np.float32),
            actions=np.zeros((T, B, 4), np.float32), logp=np.zeros((T, B), np.float32),
            values=np.zeros((T, B), np.float32), rewards=np.zeros((T, B), np.float32),
            dones=np.zeros((T, B), np.float32),
        )
        if self.is_mpc:
            N, nu = cfg.horizon, self.agent.actor.model.nu
            buf.u_init = np.zeros((T, N, B, nu), np.float32)
            if cfg.mpve:
                buf.x_pred = np.zeros((T, N, B, nx), np.float32)
                buf.gate_idx = np.zeros((T, B), np.int64)
                buf.omega0 = np.zeros((T, B, 3), np.float32)
        stats = EpisodeStats()
        mpc_time = 0.0
        for t in range(T):
            if cfg.normalize_obs:
                self.norm.update(self.obs)
            obs_n = self.norm.normalize(self.obs) if cfg.normalize_obs else self.obs.astype(np.float32)
            x0 = env.mpc_state()[:, :nx]
            t0 = time.perf_counter()
            out, value = self._policy_step(obs_n, x0)
            mpc_time += time.perf_counter() - t0
            if not (torch.isfinite(out.mean).all() and torch.isfinite(self.agent.log_std).all()):
                raise TrainingDiverged(f"policy output became non-finite at iteration {self.iteration}; stopping. "
                                       + self._last_good())
            dist = self.agent.dist(out)
            a = dist.sample()  # pre-squash sample z; the world receives dist.to_world(z)
            buf.obs[t], buf.x0[t], buf.actions[t] = obs_n, x0, a.numpy()
            buf.logp[t], buf.values[t] = dist.log_prob(a).numpy(), value.numpy()
            if self.is_mpc:
                buf.u_init[t] = self.u_prev.numpy()
                self.mpc_failures += int(out.failed.sum())
                self.mpc_unconverged += int((~out.converged & ~out.failed).sum())
                if cfg.mpve:
                    buf.x_pred[t] = out.x.numpy()
                    buf.gate_idx[t] = env.gate_idx
                    buf.omega0[t] = env.sim.qvel[:, 3:6]
            obs, reward, term, trunc, info = env.step(self.agent_action_to_env(dist.to_world(a).numpy()))
            done = term | trunc
            if np.any(trunc):  # bootstrap truncated episodes with V(final obs)
                fin = self.norm.normalize(info["final_obs"]) if cfg.normalize_obs else info["final_obs"]
                v_fin = self.agent.value(torch.as_tensor(fin)).numpy()
                reward = reward + cfg.gamma * v_fin * trunc
            buf.rewards[t], buf.dones[t] = reward, done
            if "_episode" in info:
                stats.add(info)
            if self.is_mpc:  # warm start: previous solution shifted by one stage; hover after a reset
                u = out.u
                shifted = shift_warm_start(u)
                if np.any(done):
                    shifted[:, torch.as_tensor(done)] = self.agent.actor.hover_u(int(done.sum()))
                self.u_prev = shifted
            self.obs = obs
        obs_n = self.norm.normalize(self.obs) if cfg.normalize_obs else self.obs.astype(np.float32)
        last_value = self.agent.value(torch.as_tensor(obs_n)).numpy()
        self._last_value = last_value
        return buf, stats, mpc_time

    def agent_action_to_env(self, a_norm: np.ndarray) -> np.ndarray:
        return self.scale.to_physical(a_norm)

    # ---------------- update
    def _mpve_data(self, buf: Rollout) -> tuple[torch.Tensor, torch.Tensor] | None:
        if not (self.is_mpc and self.cfg.mpve):
            return None
        T, B = buf.rewards.shape
        N = self.cfg.horizon
        xp = buf.x_pred.transpose(1, 0, 2, 3).reshape(N, T * B, -1).astype(np.float64)
        p0 = buf.x0[..., :3].reshape(T * B, 3).astype(np.float64)
        if self.cfg.mpc_model == "rotor":
            omega = xp[..., 10:13]
        else:
            u = buf.u_init.transpose(1, 0, 2, 3).reshape(N, T * B, -1)
            omega = np.concatenate([buf.omega0.reshape(1, T * B, 3), u[: N - 1, :, 1:4]], axis=0)
        obs, rew = predicted_obs_and_rewards(self.env.task, xp, p0, buf.gate_idx.reshape(T * B), omega)
        obs_n = self.norm.normalize(obs) if self.cfg.normalize_obs else obs.astype(np.float32)
        obs_n[0] = buf.obs.reshape(T * B, -1)  # the real observation at t = 0
        return torch.as_tensor(obs_n), torch.as_tensor(rew, dtype=torch.float32)

    def update(self, buf: Rollout) -> dict[str, float]:
        cfg = self.cfg
        T, B = buf.rewards.shape
        adv, ret = compute_gae(buf.rewards, buf.values, buf.dones, self._last_value, cfg.gamma, cfg.gae_lambda)
        n = T * B
        flat = {
            "obs": torch.as_tensor(buf.obs.reshape(n, -1)), "x0": torch.as_tensor(buf.x0.reshape(n, -1)),
            "actions": torch.as_tensor(buf.actions.reshape(n, 4)), "logp": torch.as_tensor(buf.logp.reshape(n)),
            "adv": torch.as_tensor(adv.reshape(n)), "ret": torch.as_tensor(ret.reshape(n)),
        }
        u_init = torch.as_tensor(buf.u_init.transpose(1, 0, 2, 3).reshape(cfg.horizon, n, -1)) \
            if self.is_mpc else None
        mpve = self._mpve_data(buf)
        lr = cfg.learning_rate(self.samples, self.iteration)
        for g in self.opt.param_groups:
            g["lr"] = lr
        mb = min(cfg.minibatch_size, n)
        logs: dict[str, list[float]] = {k: [] for k in ("pg_loss", "v_loss", "entropy", "kl", "clipfrac", "mpve_loss")}
        for _ in range(cfg.epochs):
            perm = torch.randperm(n)
            for start in range(0, n - mb + 1, mb):
                idx = perm[start : start + mb]
                out = self.agent.actor(flat["obs"][idx], flat["x0"][idx], None if u_init is None else u_init[:, idx])
                dist = self.agent.dist(out)
                logp = dist.log_prob(flat["actions"][idx])
                a = flat["adv"][idx]
                a = (a - a.mean()) / (a.std() + 1e-8)
                pg, kl, cf = ppo_policy_loss(logp, flat["logp"][idx], a, cfg.clip)
                v_loss = value_loss(self.agent.value(flat["obs"][idx]), flat["ret"][idx])
                ent = dist.entropy().mean()
                loss = pg + cfg.vf_coef * v_loss - cfg.ent_coef * ent
                if mpve is not None:
                    m_obs, m_rew = mpve[0][:, idx], mpve[1][:, idx]
                    H = m_rew.shape[0]
                    with torch.no_grad():
                        y = mpve_targets(m_rew, self.agent.value(m_obs[H]), cfg.gamma)
                    m_loss = value_loss(self.agent.value(m_obs[:H].reshape(H * mb, -1)), y.reshape(H * mb))
                    loss = loss + cfg.mpve_weight * cfg.vf_coef * m_loss
                    logs["mpve_loss"].append(float(m_loss))
                if not torch.isfinite(loss):
                    raise TrainingDiverged(f"loss became {float(loss)} at iteration {self.iteration}; stopping. "
                                           + self._last_good())
                self.opt.zero_grad(set_to_none=True)
                loss.backward()
                gnorm = nn.utils.clip_grad_norm_(self.agent.parameters(), cfg.max_grad_norm)
                if not torch.isfinite(gnorm):
                    raise TrainingDiverged(f"gradient norm became {float(gnorm)} at iteration {self.iteration}; "
                                           + self._last_good())
                self.opt.step()
                for k, v in (("pg_loss", pg), ("v_loss", v_loss), ("entropy", ent), ("kl", kl), ("clipfrac", cf)):
                    logs[k].append(float(v.detach()))
        res = {k: float(np.mean(v)) for k, v in logs.items() if v}
        res["lr"] = lr
        var = np.var(ret)
        res["explained_variance"] = float(1 - np.var(ret - buf.values) / var) if var > 0 else float("nan")
        return res

    # ---------------- diagnostics
    def _std_geomean(self) -> float:
        return float(self.agent.log_std.detach().mean().exp())

    def _entropy_collapsed(self, row: dict[str, float]) -> bool:
        """Policy std (geometric mean over the axes) below half its initial value while nothing succeeds."""
        return self._std_geomean() < 0.5 * math.exp(self.cfg.log_std_init) and not row["success_rate"] > 0

    # ---------------- main loop
    def tb(self):
        if self._tb is None:
            from torch.utils.tensorboard import SummaryWriter

            # purge_step (TB steps are samples): a resumed run first drops the events logged after its checkpoint
            self._tb = SummaryWriter(str(self.out / "tb"), purge_step=self.samples + 1 if self.samples else None)
        return self._tb

    def train(self, progress: bool = True, stop_after: int | None = None) -> list[dict[str, float]]:
        """Run until ``cfg.num_iterations`` (or ``stop_after`` more iterations, to simulate an interruption)."""
        from tqdm import tqdm

        cfg = self.cfg
        total = cfg.num_iterations
        if stop_after is not None:
            total = min(total, self.iteration + stop_after)
        bar = tqdm(total=total, initial=self.iteration, disable=not progress or self.quiet, unit="it",
                   dynamic_ncols=True)
        while self.iteration < total:
            t0 = time.perf_counter()
            failures_before, unconverged_before = self.mpc_failures, self.mpc_unconverged
            buf, stats, mpc_time = self.rollout()
            t_roll = time.perf_counter() - t0
            losses = self.update(buf)
            dt = time.perf_counter() - t0
            self.iteration += 1
            self.samples += cfg.samples_per_iteration
            row = {"iteration": self.iteration, "samples": self.samples,
                   "samples_per_s": cfg.samples_per_iteration / dt,
                   "rollout_s": t_roll, "update_s": dt - t_roll, "mpc_solve_ms": 1e3 * mpc_time / cfg.n_steps,
                   # per solve (one per sample): failed = bad input / numerical breakdown (fallback action used);
                   # nonconvergence = finite answer, but the convergence test not met within mpc_max_iter
                   "mpc_failure_rate": (self.mpc_failures - failures_before) / cfg.samples_per_iteration,
                   "mpc_nonconvergence_rate": (self.mpc_unconverged - unconverged_before) / cfg.samples_per_iteration,
                   "reward_mean": float(buf.rewards.mean()), **stats.summary(), **losses,
                   "sim_warnings": float(sum(self.env.sim.warnings.values())),
                   **{f"std_{k}": float(v)
                      for k, v in zip(ACTION_AXES, self.agent.log_std.detach().exp(), strict=True)}}
            if stats.lap_times:
                self.best_lap = float(np.nanmin([self.best_lap, *stats.lap_times]))
            row["best_lap_time"] = self.best_lap
            row["entropy_collapse"] = float(self._entropy_collapsed(row))
            self.history.append(row)
            append_jsonl(self.out / "metrics.jsonl", row)
            for k, v in row.items():
                if isinstance(v, float) and math.isfinite(v):
                    self.tb().add_scalar(k, v, self.samples)
            if self.iteration % cfg.checkpoint_every == 0 or self.iteration == cfg.num_iterations:
                self.save()
            bar.set_postfix({"sps": f"{row['samples_per_s']:.0f}", "ret": f"{row['return']:.1f}",
                             "succ": f"{row['success_rate']:.2f}", "gates": f"{row['gates_passed']:.1f}",
                             "lap": f"{self.best_lap:.2f}", "ent": f"{row['entropy']:.2f}",
                             "kl": f"{row['kl']:.3f}", "ev": f"{row['explained_variance']:.2f}"})
            if row["entropy_collapse"] and not self._collapse_warned:
                self._collapse_warned = True
                msg = (f"warning: exploration collapsed at iteration {self.iteration}: policy std "
                       f"{self._std_geomean():.3f} < half its initial {math.exp(cfg.log_std_init):.3f} while the "
                       f"success rate is 0 (see docs/training.md, 'Diagnostics')")
                if self.quiet:
                    import warnings

                    warnings.warn(msg, RuntimeWarning, stacklevel=2)
                else:
                    bar.write(msg)
            bar.update(1)
        bar.close()
        if self._tb is not None:
            self._tb.flush()
        return self.history
