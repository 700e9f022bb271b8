"""Data-parallel PPO over ``torch.distributed`` (the DD-PPO pattern), launched by ``torchrun``.

Each rank owns ``drones / world`` drones (its own env batch, seed ``seed + 1000 rank``), runs its rollouts and
MPC solves locally and computes GAE locally; the update takes ``minibatch_size / world`` samples per rank per
minibatch and averages the gradients over the ranks (one flat all-reduce per minibatch) before clipping, so
every rank takes the same Adam step and the networks stay identical. What would differ from one process over
the same samples is made global: the advantage normalization of a minibatch (mean and unbiased std over all
ranks), the observation-normalizer statistics (count / mean / M2 merged exactly), the logged losses and
episode statistics. Rank 0 alone writes the run folder (config, metrics, TensorBoard, checkpoints).

One process (``WORLD_SIZE`` unset or 1) never calls ``torch.distributed``: the trainer is bit-identical to the
single-process one. Backend: Gloo (CPUs; the MPC core is CPU-only). See docs/distributed.md.
"""

from __future__ import annotations

import contextlib
import datetime
import gc
import os
import time
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from quadrace import ConfigError

RANK_SEED_STRIDE = 1000  # rank r's env and sampling seed = seed + 1000 r


class RankLost(RuntimeError):
    """Another rank stopped (crashed, killed, unreachable): this one cannot continue alone."""


@dataclass(frozen=True)
class DistContext:
    """Where this process stands: ``rank`` of ``world`` (1 = no distribution)."""

    rank: int = 0
    world: int = 1

    @property
    def active(self) -> bool:
        return self.world > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def seed(self, base: int) -> int:
        return base + RANK_SEED_STRIDE * self.rank

    def shard(self, total: int, what: str) -> int:
        """This rank's share of a global count (drones, minibatch); it must divide evenly."""
        if total % self.world:
            raise ConfigError(f"{what} = {total} does not split over {self.world} ranks: use a multiple of "
                              f"{self.world}")
        return total // self.world


@contextlib.contextmanager
def _peers(ctx: DistContext):
    """A collective: a failure in it means another rank is gone (Gloo raises a bare RuntimeError)."""
    try:
        yield
    except RuntimeError as exc:
        raise RankLost(f"rank {ctx.rank}: lost the other ranks ({str(exc).splitlines()[0][:300]})") from None


def init_from_env(timeout_s: float = 120.0) -> DistContext:
    """The process group torchrun describes (``WORLD_SIZE``, ``RANK``, ``MASTER_ADDR``/``PORT``), or one process.

    ``timeout_s``: how long a collective waits for a silent peer before it raises (a dead rank ends the job)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistContext()
    import torch.distributed as dist

    if not dist.is_initialized():
        join_group(timeout_s=timeout_s)
    return DistContext(rank=dist.get_rank(), world=dist.get_world_size())


def join_group(rank: int | None = None, world: int | None = None, timeout_s: float = 120.0) -> None:
    """Join the Gloo process group: ``rank`` of ``world`` at ``MASTER_ADDR``/``MASTER_PORT`` (None: torchrun's
    ``RANK`` / ``WORLD_SIZE``). Every process group of quadrace's is made here.

    ``torch._dynamo`` is imported first. Imported after the group exists (the optimizer does it on its first use),
    it keeps a reference to the group (measured, torch 2.13), so ``destroy_process_group`` leaves Gloo's worker
    threads running until interpreter exit. A late tensor release of theirs then needs the GIL that a finalizing
    interpreter no longer gives, and the process aborts: "terminate called without an active exception",
    SIGABRT, a finished run's rank failing at exit (about 1 in 2 two-rank updates here; pytorch/pytorch PR
    179291 describes the mechanism). Imported first, ``destroy_process_group`` joins the threads."""
    import importlib

    import torch.distributed as dist

    importlib.import_module("torch._dynamo")
    kw = {} if rank is None else {"rank": rank, "world_size": world}
    dist.init_process_group("gloo", timeout=datetime.timedelta(seconds=timeout_s), **kw)


def gloo_threads() -> int:
    """How many of Gloo's threads this process has (Linux; 0 elsewhere): 0 after ``shutdown``."""
    tasks = "/proc/self/task"
    if not os.path.isdir(tasks):
        return 0
    names = []
    for t in os.listdir(tasks):
        with contextlib.suppress(OSError), open(f"{tasks}/{t}/comm") as f:
            names.append(f.read().strip())
    return sum("gloo" in n for n in names)


def broadcast_module(module: torch.nn.Module, ctx: DistContext) -> None:
    """Rank 0's parameters and buffers on every rank (identical starting networks)."""
    if not ctx.active:
        return
    import torch.distributed as dist

    with _peers(ctx):
        for t in list(module.parameters()) + list(module.buffers()):
            dist.broadcast(t.data, src=0)


def average_gradients(params: list[torch.nn.Parameter], ctx: DistContext) -> None:
    """grad <- mean over ranks of grad, in one flat all-reduce (parameters without a gradient count as zero)."""
    if not ctx.active:
        return
    import torch.distributed as dist

    grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
    flat = torch.cat([g.reshape(-1) for g in grads])
    with _peers(ctx):
        dist.all_reduce(flat)
    flat /= ctx.world
    offset = 0
    for p, g in zip(params, grads, strict=True):
        n = g.numel()
        if p.grad is None:
            p.grad = torch.zeros_like(p)
        p.grad.copy_(flat[offset:offset + n].view_as(p))
        offset += n


def global_sums(values: list[float] | np.ndarray, ctx: DistContext) -> np.ndarray:
    """Element-wise sum over ranks (float64)."""
    v = torch.as_tensor(np.asarray(values, dtype=np.float64))
    if ctx.active:
        import torch.distributed as dist

        with _peers(ctx):
            dist.all_reduce(v)
    return v.numpy()


def global_max(values: list[float] | np.ndarray, ctx: DistContext) -> np.ndarray:
    """Element-wise maximum over ranks (float64)."""
    v = torch.as_tensor(np.asarray(values, dtype=np.float64))
    if ctx.active:
        import torch.distributed as dist

        with _peers(ctx):
            dist.all_reduce(v, op=dist.ReduceOp.MAX)
    return v.numpy()


def normalize_advantages(a: torch.Tensor, ctx: DistContext) -> torch.Tensor:
    """(a - mean) / (std + 1e-8) over the minibatch of all ranks (std unbiased, as ``torch.std``)."""
    if not ctx.active:
        return (a - a.mean()) / (a.std() + 1e-8)
    n, s, ss = global_sums([a.numel(), float(a.double().sum()), float((a.double() ** 2).sum())], ctx)
    mean = s / n
    var = max(ss - n * mean * mean, 0.0) / (n - 1)
    return (a - mean) / (float(np.sqrt(var)) + 1e-8)


def combine_moments(parts: list[tuple[np.ndarray, np.ndarray, float]]) -> tuple[np.ndarray, np.ndarray, float]:
    """(mean, population var, count) of the union of batches given by theirs (Chan et al.'s parallel
    combination of count / mean / M2)."""
    m, v, c = parts[0]
    for mb, vb, cb in parts[1:]:
        total = c + cb
        delta = mb - m
        m2 = v * c + vb * cb + delta**2 * c * cb / total
        m, c = m + delta * cb / total, total
        v = m2 / total
    return m, v, c


def merged_moments(x: np.ndarray, ctx: DistContext) -> tuple[np.ndarray, np.ndarray, float]:
    """(mean, var, count) of the rows of ``x`` (B, *shape) over all ranks, as one pass over their union."""
    mean, var, count = x.mean(axis=0), x.var(axis=0), float(x.shape[0])
    if not ctx.active:
        return mean, var, count
    import torch.distributed as dist

    # one tensor all-gather per call (it runs every rollout step when normalize_obs is on): no pickling
    mine = torch.as_tensor(np.concatenate([mean.ravel(), var.ravel(), [count]]).astype(np.float64))
    parts = [torch.empty_like(mine) for _ in range(ctx.world)]
    with _peers(ctx):
        dist.all_gather(parts, mine)
    d = mean.size
    return combine_moments([(p[:d].numpy().reshape(mean.shape), p[d:2 * d].numpy().reshape(mean.shape),
                             float(p[-1])) for p in parts])


def gather_objects(obj: Any, ctx: DistContext) -> list[Any]:
    """Every rank's ``obj`` (picklable, small), in rank order, on every rank."""
    if not ctx.active:
        return [obj]
    import torch.distributed as dist

    out: list[Any] = [None] * ctx.world
    with _peers(ctx):
        dist.all_gather_object(out, obj)
    return out


def mean_over_ranks(v: float, ctx: DistContext) -> float:
    return float(global_sums([v], ctx)[0]) / ctx.world if ctx.active else v


def global_logs(res: dict[str, float], ret: np.ndarray, values: np.ndarray, ctx: DistContext) -> dict[str, float]:
    """An update's logged losses averaged over the ranks ("lr" as is) and the explained variance of the returns
    ``ret`` by the ``values`` over all ranks' samples."""
    keys = sorted(k for k in res if k != "lr")
    mean = global_sums([res[k] for k in keys], ctx) / ctx.world
    out = dict(zip(keys, (float(v) for v in mean), strict=True)) | {"lr": res["lr"]}
    r, e = ret.astype(np.float64).ravel(), (ret - values).astype(np.float64).ravel()
    n, sr, srr, se, see = global_sums([r.size, r.sum(), (r * r).sum(), e.sum(), (e * e).sum()], ctx)
    var_r, var_e = srr / n - (sr / n) ** 2, see / n - (se / n) ** 2
    out["explained_variance"] = float(1 - var_e / var_r) if var_r > 0 else float("nan")
    return out


GLOO_EXIT_WAIT_S = 5.0  # how long shutdown waits for Gloo's threads to end


def shutdown(ctx: DistContext) -> int:
    """Leave the process group after a run every rank finished: a barrier (every rank is done with its
    collectives), then destroy it, which ends Gloo's threads (see ``join_group``), and wait up to
    ``GLOO_EXIT_WAIT_S`` until they are gone (a collection of cycles after 0.5 s, in case one still holds the
    group). Once in a full test run here a thread was still listed right after the destroy. Returns the Gloo
    threads left (0 unless the wait timed out; then a warning says the exit may abort)."""
    if not ctx.active:
        return 0
    import torch.distributed as dist

    if dist.is_initialized():
        with _peers(ctx):
            dist.barrier()
        dist.destroy_process_group()
    t0, collected = time.monotonic(), False
    while (left := gloo_threads()) and time.monotonic() - t0 < GLOO_EXIT_WAIT_S:
        if not collected and time.monotonic() - t0 > 0.5:
            gc.collect()
            collected = True
        time.sleep(0.01)
    if left:
        warnings.warn(f"rank {ctx.rank}: {left} Gloo thread(s) still running {GLOO_EXIT_WAIT_S:.0f} s after "
                      "leaving the process group; the process may abort at exit", RuntimeWarning, stacklevel=2)
    return left


def restarted_by_launcher() -> bool:
    """torchrun's elastic agent restarted the workers (``--max-restarts``) after a failure."""
    return int(os.environ.get("TORCHELASTIC_RESTART_COUNT", "0")) > 0
