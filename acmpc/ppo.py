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
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from acmpc import distributed
from acmpc.action_smoothness import next_step_index, temporal_loss
from acmpc.build import make_agent, make_env
from acmpc.checkpoint import CHECKPOINT_NAME, load_checkpoint, save_checkpoint, save_config
from acmpc.checkpoint_contents import check_resume
from acmpc.checkpoint_selection import is_better, selection_eval, write_best
from acmpc.config import TrainConfig
from acmpc.distributed import DistContext, RankLost
from acmpc.mpve import mpve_pairs, rollout_predictions
from acmpc.normalizer import RunningMeanStd
from acmpc.policy import ActionScale, shift_warm_start, state_size
from acmpc.rollout_buffer import EpisodeStats, Rollout, compute_gae
from acmpc.run_folder import (
    check_new_run_folder,
    last_good_message,
    remove_orphan_temps,
    resumed_config,
)
from acmpc.train_log import TrainingLog
from acmpc.trainer_state import checkpoint_payload, restore_trainer
from acmpc.update_diagnostics import UpdateDiagnostics, grad_norm

ACTION_AXES = ("c", "wx", "wy", "wz")  # names of the 4 normalized action axes in logs


class TrainingDiverged(RuntimeError):
    """A loss or gradient became NaN/inf; the last good checkpoint is kept."""


# --------------------------------------------------------------------------------------------- the losses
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


def exploration_collapsed(std: float, init_std: float, success_rate: float, gates_passed: float) -> bool:
    """Exploration collapsed before anything was learned: the policy std (geometric mean over the axes) is below
    half its initial value while no episode succeeds and fewer than one gate is passed per episode on average.
    The gate count keeps it quiet for a policy that is learning the track but has not flown a lap yet: from an
    initial std of 1.0 the std halves on the way (measured: two seeds at log-std 0.0 crossed half at a return of
    59-64, several gates, and went on to fly), while the one real collapse seen (no MPVE, lambda 0.5, seed 2)
    crossed it at 0.2 gates. NaN counts (no episode ended) are read as nothing passed."""
    learned = success_rate > 0 or gates_passed >= 1.0
    return std < 0.5 * init_std and not learned


ADAPTIVE_LR_MIN, ADAPTIVE_LR_MAX = 1e-5, 1e-2  # rsl_rl's bounds


def adapt_lr(lr: float, kl: float, desired_kl: float) -> float:
    """rsl_rl's KL-adaptive LR: / 1.5 when the step's KL is above twice the desired one, x 1.5 when below half of
    it, kept in [ADAPTIVE_LR_MIN, ADAPTIVE_LR_MAX]. A PPO step of fixed LR moves the policy by a KL that grows as
    its std shrinks ((d mu / sigma)^2); this keeps the step's KL near ``desired_kl`` instead."""
    if kl > 2.0 * desired_kl:
        return max(ADAPTIVE_LR_MIN, lr / 1.5)
    if kl < 0.5 * desired_kl:
        return min(ADAPTIVE_LR_MAX, lr * 1.5)
    return lr


def value_loss(v_new: torch.Tensor, returns: torch.Tensor) -> torch.Tensor:
    return 0.5 * ((v_new - returns) ** 2).mean()


# --------------------------------------------------------------------------------------------- the trainer
# make_env / make_agent live in acmpc.build (inference needs them without the trainer); the rollout buffers and
# GAE in acmpc.rollout_buffer; resume rules and run-folder clean-ups in acmpc.run_folder.
class Trainer:
    def __init__(self, cfg: TrainConfig, out: str | Path, resume: bool = False, quiet: bool = False,
                 changes: dict[str, Any] | None = None, ctx: DistContext | None = None):
        """``resume``: continue the checkpoint in ``out``; ``changes`` = the settings asked for explicitly (the
        CLI's flags), checked by ``resumed_config`` (default: only ``cfg.iterations`` if set). ``ctx``: this
        process's rank (default: what torchrun's environment says, else one process; ``acmpc.distributed``)."""
        self.out = Path(out)
        self.ctx = ctx or distributed.init_from_env()
        self.quiet = quiet or not self.ctx.is_main
        ckpt = None
        if not resume and distributed.restarted_by_launcher() and (self.out / CHECKPOINT_NAME).exists():
            resume = True  # torchrun restarted the job after a rank failed: continue from the last checkpoint
        if not resume:
            check_new_run_folder(self.out)
        if self.ctx.is_main:
            remove_orphan_temps(self.out)
        if resume:
            ckpt = load_checkpoint(self.out)
            source = str(self.out / CHECKPOINT_NAME)
            check_resume(ckpt, source)
            saved = TrainConfig.from_checkpoint(ckpt["config"], source=source)
            if changes is None:
                changes = {"iterations": cfg.iterations} if cfg.iterations else {}
            cfg = resumed_config(saved, changes, int(ckpt["iteration"]), source)
        # store the agent's defaults explicitly, so the checkpoint says what was used
        cfg = dataclasses.replace(cfg, init_log_std=cfg.log_std_init, squash=cfg.action_squash)
        self.cfg = cfg.validate()
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        torch.manual_seed(cfg.seed)
        self.drones = self.ctx.shard(cfg.drones, "drones")  # this rank's share of the world batch
        self.env = make_env(cfg, num_envs=self.drones, seed=self.ctx.seed(cfg.seed))
        self.agent = make_agent(cfg, self.env)
        if self.ctx.active:  # same networks on every rank, different action samples
            distributed.broadcast_module(self.agent, self.ctx)
            torch.manual_seed(self.ctx.seed(cfg.seed))
        self.opt = torch.optim.Adam(self.agent.parameters(), lr=cfg.lr, eps=1e-5)
        self.norm = RunningMeanStd((self.env.obs_dim,))
        self.scale = ActionScale.for_env(self.env)
        self.is_mpc = cfg.agent == "acmpc"
        self.iteration, self.samples = 0, 0
        self.obs, _ = self.env.reset(seed=self.ctx.seed(cfg.seed))
        self.u_prev = self.agent.actor.hover_u(self.drones) if self.is_mpc else None
        self.history: list[dict[str, float]] = []
        self.mpc_failures = 0
        self.mpc_unconverged = 0  # solves that ended at max_iter without meeting the solver's convergence test
        self.best_lap = float("nan")  # s, fastest successful training lap so far (real starts only)
        self.best_selection: dict[str, Any] | None = None  # best selection eval so far (RUN/best), rank 0
        self._collapse_warned = False
        if ckpt is not None:
            restore_trainer(self, ckpt)
        if self.ctx.is_main:
            self.out.mkdir(parents=True, exist_ok=True)
            save_config(self.out / "config.yaml", self.cfg.to_dict())

    # ---------------- checkpointing (contents: acmpc.trainer_state)
    def save(self) -> None:
        payload = checkpoint_payload(self)  # every rank: its drones' state is gathered
        if self.ctx.is_main:
            save_checkpoint(self.out / CHECKPOINT_NAME, payload)

    # ---------------- rollout
    def _normalize(self, obs: np.ndarray) -> np.ndarray:
        """float32 observations as the networks see them (running mean/std if ``normalize_obs``)."""
        return self.norm.normalize(obs) if self.cfg.normalize_obs else obs.astype(np.float32)

    def _policy_step(self, obs_n: np.ndarray, x0: np.ndarray):
        obs_t = torch.as_tensor(obs_n)
        x0_t = torch.as_tensor(x0, dtype=torch.float32)
        out = self.agent.actor(obs_t, x0_t, self.u_prev)
        return out, self.agent.value(obs_t)

    @torch.no_grad()
    def rollout(self) -> tuple[Rollout, EpisodeStats, float]:
        """``n_steps`` steps of every drone -> (buffer, episode statistics, s spent in the policy). Also sets the
        iteration's rollout diagnostics: ``_active_u0`` and ``_reward_terms`` ({"reward_<term>": mean per step and
        drone over the whole world batch}, from the env's ``info["reward_terms"]``)."""
        cfg, env = self.cfg, self.env
        T, B = cfg.n_steps, self.drones
        nx = state_size(self.agent.actor)
        mpc = (cfg.horizon, self.agent.actor.model.nu) if self.is_mpc else None
        buf = Rollout.allocate(T, B, env.obs_dim, nx, mpc=mpc, mpve=self.is_mpc and cfg.mpve)
        stats = EpisodeStats()
        mpc_time = 0.0
        failures = unconverged = active_u0 = 0
        term_sums: dict[str, float] = {}  # per term: the sum over steps of the env's batch means
        for t in range(T):
            if cfg.normalize_obs:
                if self.ctx.active:  # every rank folds in the same merged batch: identical normalizers
                    self.norm.update_moments(*distributed.merged_moments(self.obs, self.ctx))
                else:
                    self.norm.update(self.obs)
            obs_n = self._normalize(self.obs)
            x0 = env.mpc_state()[:, :nx]
            t0 = time.perf_counter()
            out, value = self._policy_step(obs_n, x0)
            mpc_time += time.perf_counter() - t0
            if not (torch.isfinite(out.mean).all() and torch.isfinite(self.agent.log_std).all()):
                raise TrainingDiverged(f"policy output became non-finite at iteration {self.iteration}; stopping. "
                                       + last_good_message(self.out))
            dist = self.agent.dist(out)
            a = dist.sample()  # pre-squash sample z; the world receives dist.to_world(z)
            buf.obs[t], buf.x0[t], buf.actions[t] = obs_n, x0, a.numpy()
            buf.logp[t], buf.values[t] = dist.log_prob(a).numpy(), value.numpy()
            if self.is_mpc:
                buf.u_init[t] = self.u_prev.numpy()
                failures += int(out.failed.sum())
                unconverged += int((~out.converged & ~out.failed).sum())
                active_u0 += int(out.active[0].sum())
                if cfg.mpve:
                    buf.x_pred[t] = out.x.numpy()
                    buf.gate_idx[t] = env.gate_idx
                    buf.omega0[t] = env.sim.qvel[:, 3:6]
            obs, reward, term, trunc, info = env.step(self.agent_action_to_env(dist.to_world(a).numpy()))
            done = term | trunc
            for k, v in info["reward_terms"].items():
                term_sums[k] = term_sums.get(k, 0.0) + v
            if np.any(trunc):  # bootstrap truncated episodes with V(final obs)
                fin = self._normalize(info["final_obs"])
                v_fin = self.agent.value(torch.as_tensor(fin)).numpy()
                reward = reward + cfg.gamma * v_fin * trunc
            buf.rewards[t], buf.dones[t] = reward, done
            if "episode_end" in info:
                stats.add(info)
            if self.is_mpc:  # warm start: previous solution shifted by one stage; hover after a reset
                u = out.u
                shifted = shift_warm_start(u)
                if np.any(done):
                    shifted[:, torch.as_tensor(done)] = self.agent.actor.hover_u(int(done.sum()))
                self.u_prev = shifted
            self.obs = obs
        obs_n = self._normalize(self.obs)
        last_value = self.agent.value(torch.as_tensor(obs_n)).numpy()
        self._last_value = last_value
        terms = np.array(list(term_sums.values())) / T
        if self.ctx.active:  # the logged counts and episode statistics are the whole world batch's
            # one all-reduce; every rank has the same terms in the same order (one task, one config)
            sums = distributed.global_sums([failures, unconverged, active_u0, *terms], self.ctx)
            failures, unconverged, active_u0 = (int(v) for v in sums[:3])
            terms = sums[3:] / self.ctx.world  # equal shards: the mean of the ranks' means is the batch's
            stats = EpisodeStats.merged(distributed.gather_objects(stats, self.ctx))
        self._reward_terms = {f"reward_{k}": float(v) for k, v in zip(term_sums, terms, strict=True)}
        self.mpc_failures += failures
        self.mpc_unconverged += unconverged
        # share of the first-stage MPC inputs (samples x nu) held at a bound
        self._active_u0 = active_u0 / (T * cfg.drones * self.agent.actor.model.nu) if self.is_mpc else float("nan")
        return buf, stats, mpc_time

    def agent_action_to_env(self, a_norm: np.ndarray) -> np.ndarray:
        return self.scale.to_physical(a_norm)

    # ---------------- update
    def update(self, buf: Rollout, schedule: list[list[torch.Tensor]] | None = None) -> dict[str, float]:
        """``epochs`` passes of minibatch steps over ``buf``. ``schedule`` (epochs x minibatches of indices into
        the flattened (T * B) samples): the minibatches to use instead of a fresh permutation per epoch (the
        distributed-equivalence test gives each rank its part of one global schedule). Returns the row's loss
        and diagnostic keys (``acmpc.update_diagnostics``)."""
        diag = UpdateDiagnostics(self.agent.actor)  # extremes, gradient norms, MPC and cost-map statistics
        try:
            return self._update(buf, schedule, diag)
        finally:
            diag.close()

    def _update(self, buf: Rollout, schedule: list[list[torch.Tensor]] | None, diag: UpdateDiagnostics
                ) -> dict[str, float]:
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
        mpve = None
        if self.is_mpc and cfg.mpve:
            mpve = rollout_predictions(self.env.task, buf.x_pred, buf.x0, buf.u_init, buf.omega0, buf.gate_idx,
                                       buf.obs, cfg.mpc_model, self._normalize)
        adaptive = cfg.lr_schedule == "adaptive"
        # adaptive: the LR the last update ended with (the optimizer's, checkpointed with it; cfg.lr at first)
        lr = float(self.opt.param_groups[0]["lr"]) if adaptive else cfg.learning_rate(self.samples, self.iteration)
        self._set_lr(lr)
        mb = self.ctx.shard(min(cfg.minibatch_size, n * self.ctx.world), "minibatch_size")  # per rank
        nxt = torch.as_tensor(next_step_index(buf.dones)) if cfg.smooth_coef else None
        logs: dict[str, list[float]] = {k: [] for k in ("pg_loss", "v_loss", "entropy", "kl", "clipfrac", "mpve_loss",
                                                        "smooth_loss")}
        epochs_run = 0.0
        rollback = cfg.target_kl is not None and cfg.kl_stop == "rollback"
        kl_stop_each_step = cfg.target_kl is not None and cfg.kl_stop in ("minibatch", "rollback")
        stopped = False
        before_step: tuple[dict, dict] | None = None  # rollback: parameters and Adam state before the last step
        kl_rejected = res_kl_end = float("nan")
        for epoch in range(cfg.epochs):
            if schedule is None:
                perm = torch.randperm(n)
                batches = [perm[start : start + mb] for start in range(0, n - mb + 1, mb)]
            else:
                batches = schedule[epoch]
            for idx in batches:
                out = self.agent.actor(flat["obs"][idx], flat["x0"][idx], None if u_init is None else u_init[:, idx])
                dist = self.agent.dist(out)
                logp = dist.log_prob(flat["actions"][idx])
                a = flat["adv"][idx]
                a = distributed.normalize_advantages(a, self.ctx)  # over the whole minibatch (all ranks)
                pg, kl, cf = ppo_policy_loss(logp, flat["logp"][idx], a, cfg.clip)
                # SB3's early stop: this minibatch's KL is the current policy's (after the steps taken so far) against
                # the rollout policy, so the update ends before a step from a policy already too far away; the first
                # step always runs (its KL is rounding only). Every rank reads the global mean: they stop together.
                if (kl_stop_each_step or adaptive) and logs["kl"]:
                    kl_now = distributed.mean_over_ranks(float(kl), self.ctx)
                    if kl_stop_each_step and kl_now > cfg.target_kl:
                        stopped = True
                        if rollback:  # the last step took the policy out of the trust region: undo it
                            kl_rejected = kl_now
                            self._restore(before_step)
                            epochs_run -= 1.0 / len(batches)
                            kl_now = logs["kl"][-1]  # the restored policy's KL, measured before that step
                        break
                    if adaptive:  # rsl_rl's rule (PPO.update, schedule "adaptive"), on this step's LR
                        lr = adapt_lr(lr, kl_now, cfg.desired_kl)
                        self._set_lr(lr)
                diag.step(logp.detach() - flat["logp"][idx], float(kl), out)
                v_loss = value_loss(self.agent.value(flat["obs"][idx]), flat["ret"][idx])
                ent = dist.entropy().mean()
                loss = pg + cfg.vf_coef * v_loss - cfg.ent_coef * ent
                if mpve is not None:
                    m_loss = value_loss(*mpve_pairs(self.agent.value, mpve[0][:, idx], mpve[1][:, idx], cfg.gamma))
                    loss = loss + cfg.mpve_weight * cfg.vf_coef * m_loss
                    logs["mpve_loss"].append(float(m_loss.detach()))
                if nxt is not None:  # CAPS temporal term: the same drone's next step, within its episode
                    j = nxt[idx]
                    has = j >= 0
                    j = j[has]
                    out_next = self.agent.actor(flat["obs"][j], flat["x0"][j], None if u_init is None else u_init[:, j])
                    s_loss = temporal_loss(out.mean[has], out_next.mean)
                    loss = loss + cfg.smooth_coef * s_loss
                    logs["smooth_loss"].append(float(s_loss.detach()))
                if not torch.isfinite(loss):
                    raise TrainingDiverged(f"loss became {float(loss)} at iteration {self.iteration}; stopping. "
                                           + last_good_message(self.out))
                self.opt.zero_grad(set_to_none=True)
                loss.backward()
                distributed.average_gradients(list(self.agent.parameters()), self.ctx)  # mean over ranks
                g_actor = grad_norm(self.agent.actor.parameters())  # AC-MPC: the cost map (the MPC has none)
                g_critic = grad_norm(self.agent.critic.parameters())
                gnorm = nn.utils.clip_grad_norm_(self.agent.parameters(), cfg.max_grad_norm)
                diag.gradients(float(gnorm), g_actor, g_critic)
                if not torch.isfinite(gnorm):
                    raise TrainingDiverged(f"gradient norm became {float(gnorm)} at iteration {self.iteration}; "
                                           + last_good_message(self.out))
                if rollback:
                    before_step = self._snapshot()
                self.opt.step()
                for k, v in (("pg_loss", pg), ("v_loss", v_loss), ("entropy", ent), ("kl", kl), ("clipfrac", cf)):
                    logs[k].append(float(v.detach()))
                epochs_run += 1.0 / len(batches)  # fractional where a minibatch stop cut an epoch short
            if stopped:
                break
            epochs_run = float(round(epochs_run))  # a whole epoch: no rounding error carried on
            if cfg.target_kl is not None and cfg.kl_stop == "epoch" and batches:  # the global mean: all ranks stop
                epoch_kl = distributed.mean_over_ranks(float(np.mean(logs["kl"][-len(batches):])), self.ctx)
                if epoch_kl > cfg.target_kl:
                    break
        if rollback and not stopped and before_step is not None:  # the last step too (a fixed minibatch: no RNG)
            kl_now = distributed.mean_over_ranks(self._minibatch_kl(flat, u_init, batches[0]), self.ctx)
            if kl_now > cfg.target_kl:
                stopped, kl_rejected = True, kl_now
                self._restore(before_step)
                epochs_run -= 1.0 / len(batches)
                kl_now = logs["kl"][-1]
            else:
                res_kl_end = kl_now
        res = {k: float(np.mean(v)) for k, v in logs.items() if v}
        res["lr"] = lr  # linear: this update's; adaptive: the last step's
        res["epochs_run"] = epochs_run
        if stopped:
            res["kl_at_stop"] = kl_now  # how far the policy had gone when the update ended (not in "kl": no step)
        if rollback:  # the KL of the policy the update returns, and of the step it refused (NaN: none)
            res["kl_end"] = kl_now if stopped else res_kl_end
            res["kl_rollback"] = float(stopped)
            res["kl_rejected"] = kl_rejected
        if self.ctx.active:
            res = distributed.global_logs(res, ret, buf.values, self.ctx)
        else:
            var = np.var(ret)
            res["explained_variance"] = float(1 - np.var(ret - buf.values) / var) if var > 0 else float("nan")
        return res | diag.summary(self.ctx)  # after global_logs: extremes over ranks, not their mean

    def _snapshot(self) -> tuple[dict, dict]:
        """Copies of the agent's parameters and the optimizer's state (a few MB; the MPC has no parameters)."""
        params = {k: v.detach().clone() for k, v in self.agent.state_dict().items()}
        opt = self.opt.state_dict()
        opt_state = {i: {k: v.clone() if torch.is_tensor(v) else v for k, v in st.items()}
                     for i, st in opt["state"].items()}
        return params, {"state": opt_state, "param_groups": [dict(g) for g in opt["param_groups"]]}

    def _restore(self, snapshot: tuple[dict, dict] | None) -> None:
        assert snapshot is not None, "a rollback needs a step to undo"
        params, opt = snapshot
        self.agent.load_state_dict(params)
        self.opt.load_state_dict(opt)

    @torch.no_grad()
    def _minibatch_kl(self, flat: dict[str, torch.Tensor], u_init: torch.Tensor | None, idx: torch.Tensor) -> float:
        """Approximate KL of the current policy against the rollout's on the samples ``idx``."""
        out = self.agent.actor(flat["obs"][idx], flat["x0"][idx], None if u_init is None else u_init[:, idx])
        log_ratio = self.agent.dist(out).log_prob(flat["actions"][idx]) - flat["logp"][idx]
        return float(((log_ratio.exp() - 1.0) - log_ratio).mean())

    def _set_lr(self, lr: float) -> None:
        for g in self.opt.param_groups:
            g["lr"] = lr

    # ---------------- diagnostics
    def _std_geomean(self) -> float:
        return float(self.agent.log_std.detach().mean().exp())

    def _entropy_collapsed(self, row: dict[str, float]) -> bool:
        return exploration_collapsed(self._std_geomean(), math.exp(self.cfg.log_std_init), row["success_rate"],
                                     row["gates_passed"])

    def _select(self) -> dict[str, float]:
        """Selection eval on the training world; a better policy than any before becomes RUN/best
        (``acmpc.checkpoint_selection``). Before the checkpoint, which stores the best score."""
        result = selection_eval(self)
        if is_better(result, self.best_selection):
            self.best_selection = result
            write_best(self, result)
        return {"select_success": result["success"], "select_lap": result["lap"], "select_return": result["return"]}

    # ---------------- main loop
    def train(self, progress: bool = True, stop_after: int | None = None) -> list[dict[str, float]]:
        """Run until ``cfg.num_iterations`` (or ``stop_after`` more iterations, to simulate an interruption)."""
        cfg = self.cfg
        total = cfg.num_iterations
        if stop_after is not None:
            total = min(total, self.iteration + stop_after)
        log = TrainingLog(self.out, self.samples, total, self.iteration, show=progress and not self.quiet,
                          hparams=dataclasses.asdict(cfg))
        try:
            self._train_loop(total, log)
        except RankLost as exc:
            raise RankLost(f"{exc} at iteration {self.iteration}; stopping. {last_good_message(self.out)}") from None
        finally:
            log.close()
        return self.history

    def _train_loop(self, total: int, log: TrainingLog) -> None:
        cfg = self.cfg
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
                   "mpc_active_u0": self._active_u0,
                   "reward_mean": distributed.mean_over_ranks(float(buf.rewards.mean()), self.ctx),
                   **self._reward_terms,  # reward_<term>: what reward_mean is made of (docs/training.md)
                   **stats.summary(), **losses,
                   "sim_warnings": float(sum(self.env.sim.warnings.values())),
                   **{f"std_{k}": float(v)
                      for k, v in zip(ACTION_AXES, self.agent.log_std.detach().exp(), strict=True)}}
            if stats.lap_times:
                self.best_lap = float(np.nanmin([self.best_lap, *stats.lap_times]))
            row["best_lap_time"] = self.best_lap
            row["entropy_collapse"] = float(self._entropy_collapsed(row))
            if self.ctx.is_main and cfg.select_every and (self.iteration % cfg.select_every == 0
                                                          or self.iteration == cfg.num_iterations):
                row |= self._select()
            self.history.append(row)
            if self.ctx.is_main:  # before the checkpoint: rows past the checkpoint are dropped on resume
                log.write(row)
            if self.iteration % cfg.checkpoint_every == 0 or self.iteration == cfg.num_iterations:
                self.save()
            if row["entropy_collapse"] and not self._collapse_warned and self.ctx.is_main:
                self._collapse_warned = True
                log.warn(f"warning: exploration collapsed at iteration {self.iteration}: policy std "
                         f"{self._std_geomean():.3f} < half its initial {math.exp(cfg.log_std_init):.3f} while the "
                         f"success rate is 0 (see docs/training.md, 'Diagnostics')")
