"""Several seeds of one configuration, and the spread of their results (``quadrace train --seeds 0,1,2``).

Layout: ``OUT/s<seed>/`` is an ordinary run folder per seed (resumable on its own), ``OUT/seeds.json`` and
``OUT/seeds.md`` the per-seed rows and the spread. Re-running the same command resumes unfinished seeds and
reuses finished ones (their ``eval.json``), so a killed multi-seed job loses at most one checkpoint interval.
``jobs > 1`` trains seeds in separate processes, one torch thread each (two multi-threaded trainings on a
shared machine slow each other down many times over).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import shutil
import signal
import sys
import threading
from collections.abc import Iterator
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from acmpc.checkpoint import CHECKPOINT_NAME, atomic_write_text, load_checkpoint
from acmpc.config import TrainConfig

EVAL_NAME = "eval.json"
COPIED_NAME = "copied_from.txt"  # a seed folder copied from another study's finished run: the source folder
#: config fields that may differ between a run and the seed it stands for (the budget is checked by train_one)
NOT_SHAPING = frozenset({"seed", "threads", "iterations", "total_samples", "eval_episodes", "select_every"})


def first_samples_at(metrics: list[dict[str, Any]], key: str, level: float) -> int | None:
    """Samples at the first iteration whose training ``key`` reached ``level`` (None if never)."""
    for row in metrics:
        v = row.get(key)
        if v is not None and math.isfinite(v) and v >= level:
            return int(row["samples"])
    return None


def read_metrics(run: Path) -> list[dict[str, Any]]:
    path = run / "metrics.jsonl"
    rows = []
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                rows.append(json.loads(line))
            except ValueError:
                continue  # a line cut by a kill
    return rows


def train_one(cfg: TrainConfig, run: str, progress: bool = False) -> dict[str, Any]:
    """Train (or resume, or reuse) one seed's run folder and evaluate it; returns its row."""
    import time

    from acmpc.checkpoint_selection import shipped_policy
    from acmpc.evaluate import evaluate
    from acmpc.ppo import Trainer
    from acmpc.train_log import write_final_eval

    run_dir = Path(run)
    done = run_dir / EVAL_NAME
    trained = _trained_iterations(cfg, run_dir)
    copied = run_dir / COPIED_NAME
    origin = {"copied_from": copied.read_text().strip()} if copied.exists() else {}
    if done.exists() and trained in (None, cfg.num_iterations):
        # finished at this budget: reuse it, naming the folder it is in now (it may have been copied or moved)
        return {**json.loads(done.read_text()), "run": str(run_dir), **origin}
    if done.exists():  # finished at a shorter budget: keep its eval beside the run, then train it on
        shorter = json.loads(done.read_text()).get("samples", trained * cfg.samples_per_iteration)
        done.replace(run_dir / f"eval_{shorter}_samples.json")
    earlier = sorted(int(f.name.split("_")[1]) for f in run_dir.glob("eval_*_samples.json"))
    resume = (run_dir / CHECKPOINT_NAME).exists()
    t0 = time.perf_counter()
    trainer = Trainer(cfg, run_dir, resume=resume, quiet=not progress,
                      changes={"iterations": cfg.iterations, "total_samples": cfg.total_samples})
    trainer.train(progress=progress)
    wall = time.perf_counter() - t0
    summary = evaluate(shipped_policy(run_dir, trainer.cfg), episodes=cfg.eval_episodes or 64)
    metrics = read_metrics(run_dir)
    row = {
        "seed": cfg.seed, "run": str(run_dir), "samples": trainer.samples,
        "wall_s_this_process": wall, "resumed": resume,
        "eval_success_rate": summary["success_rate"], "eval_lap_time": summary["lap_time_mean"],
        "eval_gates_passed": summary["gates_passed_mean"], "eval_mean_speed": summary["mean_speed"],
        "samples_to_train_success_0.9": first_samples_at(metrics, "success_rate", 0.9),
        "final_entropy": metrics[-1].get("entropy") if metrics else None,
        "eval": summary,
    }
    if earlier:  # this run was finished (and evaluated) at these shorter budgets before
        row["extended_from_samples"] = earlier
    row |= origin
    atomic_write_text(done, json.dumps(row, indent=1, default=float))
    write_final_eval(run_dir, trainer.samples, summary)  # after eval.json: a run that has one is not evaluated again
    return row


def _trained_iterations(cfg: TrainConfig, run_dir: Path) -> int | None:
    """Iterations the checkpoint in ``run_dir`` has completed (None without one), checked against the budget
    ``cfg`` asks for: a run trained further than that is refused (it cannot be shortened), and so is extending a
    finished run whose LR was annealed over its own iteration count (``lr_anneal_samples: null``: training it on
    would not give the run a longer budget gives). A shorter run whose LR follows the sample count is extended:
    its first samples are the longer run's (``TrainConfig.learning_rate``; the checkpoint holds the RNG state)."""
    from quadrace import ConfigError

    ck = run_dir / CHECKPOINT_NAME
    if not ck.exists():
        return None
    state = load_checkpoint(ck)
    done, saved = int(state["iteration"]), TrainConfig.from_checkpoint(state["config"], source=str(ck))
    why = _budget_problem(saved, done, cfg, finished=(run_dir / EVAL_NAME).exists())
    if why:
        raise ConfigError(f"{run_dir}: {why}; use another --out")
    return done


def _budget_problem(saved: TrainConfig, done: int, cfg: TrainConfig, finished: bool) -> str | None:
    """Why a run of ``saved``'s config at ``done`` iterations cannot stand for ``cfg``'s budget (None if it can):
    trained further (a run cannot be shortened), or finished short with its LR annealed over its own iterations."""
    if done > cfg.num_iterations:
        return (f"trained for {done} iterations ({done * cfg.samples_per_iteration:,} samples), more than the "
                f"{cfg.num_iterations} asked for; a run cannot be shortened: ask for its budget")
    if done < cfg.num_iterations and finished and saved.lr_anneal_samples is None:
        return (f"finished at {done} iterations with its LR annealed over them (lr_anneal_samples: null), so "
                f"training it on to {cfg.num_iterations} would not be a {cfg.num_iterations}-iteration run")
    return None


def _spread(values: list[float | None]) -> dict[str, float | None]:
    v = np.array([x for x in values if x is not None], dtype=float)
    if v.size == 0:
        return {"mean": None, "std": None, "min": None, "max": None, "n": 0}
    return {"mean": float(v.mean()), "std": float(v.std()), "min": float(v.min()), "max": float(v.max()),
            "n": int(v.size)}


def summarize(rows: list[dict[str, Any]]) -> dict[str, Any]:
    keys = ("eval_success_rate", "eval_lap_time", "eval_gates_passed", "samples_to_train_success_0.9")
    return {"seeds": [r["seed"] for r in rows], "rows": rows, "spread": {k: _spread([r.get(k) for r in rows])
                                                                         for k in keys}}


def format_table(result: dict[str, Any]) -> str:
    lines = ["| seed | samples | eval success | lap time (s) | gates | samples to 90 % training success |",
             "|---|---|---|---|---|---|"]

    def f(x: Any, fmt: str) -> str:
        return "-" if x is None else format(x, fmt)

    for r in result["rows"]:
        lines.append(f"| {r['seed']} | {r['samples']:,} | {100 * r['eval_success_rate']:.1f} % | "
                     f"{f(r['eval_lap_time'], '.2f')} | {r['eval_gates_passed']:.2f} | "
                     f"{f(r['samples_to_train_success_0.9'], ',')} |")
    s = result["spread"]["eval_success_rate"]
    lap = result["spread"]["eval_lap_time"]
    lines.append("")
    lines.append(f"{len(result['rows'])} seeds: eval success mean {100 * s['mean']:.1f} % (min {100 * s['min']:.1f}, "
                 f"max {100 * s['max']:.1f}); lap time "
                 + ("-" if lap["n"] == 0 else f"{lap['mean']:.2f} s (min {lap['min']:.2f}, max {lap['max']:.2f}, "
                                              f"{lap['n']} seeds with laps)"))
    return "\n".join(lines)


def train_seeds(cfg: TrainConfig, seeds: list[int], out: str | Path, jobs: int = 1,
                progress: bool = True) -> dict[str, Any]:
    """Train ``cfg`` once per seed into ``out/s<seed>`` and write ``seeds.json`` / ``seeds.md`` (the spread)."""
    return train_seed_groups([(cfg, seeds, out)], jobs=jobs, progress=progress)[0]


def train_seed_groups(groups: list[tuple[TrainConfig, list[int], str | Path]], jobs: int = 1,
                      progress: bool = True) -> list[dict[str, Any]]:
    """``train_seeds`` for several (config, seeds, out) groups at once (a study's arms): all their runs share one
    pool of ``jobs`` processes, so no core waits for an arm's last seed while the next arm's runs queue. Every
    seed folder is checked against its config before anything trains. Returns each group's result."""
    tasks = []
    for cfg, seeds, out in groups:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        for seed in seeds:  # a finished seed folder must belong to this config (except seed/threads/iterations)
            ck = out / f"s{seed}" / CHECKPOINT_NAME
            if ck.exists():
                saved = TrainConfig.from_checkpoint(load_checkpoint(ck)["config"], source=str(ck))
                _check_same(saved, cfg, ck)
        tasks += [(dataclasses.replace(cfg, seed=s, threads=1 if jobs > 1 else cfg.threads), str(out / f"s{s}"))
                  for s in seeds]
    if jobs <= 1:
        rows = [train_one(c, r, progress=progress) for c, r in tasks]
    else:
        # a Pool, not a ProcessPoolExecutor: leaving its block terminates the workers, and SIGTERM on this process
        # leaves it (a `kill` of a study used to leave its trainings running on as orphans)
        with get_context("spawn").Pool(jobs) as pool, _sigterm_exits():
            rows = pool.starmap(train_one, tasks, chunksize=1)
            # done: let the workers exit on their own (terminating them mid-exit left a semaphore of theirs behind,
            # "resource_tracker: ... leaked semaphore objects" at shutdown)
            pool.close()
            pool.join()
    results, start = [], 0
    for _, seeds, out in groups:
        result = summarize(rows[start:start + len(seeds)])
        start += len(seeds)
        atomic_write_text(Path(out) / "seeds.json", json.dumps(result, indent=1, default=float))
        atomic_write_text(Path(out) / "seeds.md", format_table(result) + "\n")
        results.append(result)
    return results


@contextlib.contextmanager
def _sigterm_exits() -> Iterator[None]:
    """Inside: SIGTERM raises SystemExit(143) (so the worker pool's block is left and its workers terminated)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def _check_same(saved: TrainConfig, cfg: TrainConfig, where: Path) -> None:
    from quadrace import ConfigError

    diff = differing_fields(saved, cfg, NOT_SHAPING)
    if diff:
        a, b = saved.to_dict(), resolved_config_dict(cfg)
        k = diff[0]
        raise ConfigError(f"{where}: this seed folder was trained with {k}={a[k]!r}, not {b.get(k)!r}; "
                          f"use another --out")


def resolved_config_dict(cfg: TrainConfig) -> dict[str, Any]:
    """``cfg`` as a dict with the agent-dependent defaults (init_log_std, squash) resolved: how two configs are
    compared."""
    d = cfg.to_dict()
    d["init_log_std"] = cfg.log_std_init  # the Trainer stores the resolved defaults
    d["squash"] = cfg.action_squash
    return d


def differing_fields(saved: TrainConfig, cfg: TrainConfig, ignore: frozenset[str]) -> list[str]:
    """Fields (not in ``ignore``) in which ``saved`` (a run's stored config, init_log_std resolved) differs from
    ``cfg`` (resolved here)."""
    a, b = saved.to_dict(), resolved_config_dict(cfg)
    return [k for k in a if k not in ignore and a[k] != b.get(k)]


def copy_finished_runs(cfg: TrainConfig, seeds: list[int], out: str | Path, sources: list[str | Path],
                       log=print) -> list[tuple[str, str]]:
    """Fill the seed folders of ``out`` that hold no run yet with copies of finished runs of the same
    configuration and seed found in ``sources`` (folders of other multi-seed jobs or studies: ``SRC/s<seed>`` or
    ``SRC/<arm>/s<seed>``), so an arm that equals another study's arm (the cost study's ``diag`` is the MPVE
    study's ``no_mpve_lambda0.95`` and the exploration study's ``acmpc_logstd-1.2``) is trained once. Same
    configuration: every field but seed-independent bookkeeping (threads, ``select_every``) and the budget; the
    eval is reused only with the same ``eval_episodes``. Of several matches the one trained closest to, but not
    past, this budget is taken (``train_one`` trains a shorter one on). A copy, not a link: training it on leaves
    the source as it was. The copy names its source in ``copied_from.txt`` (and its rows in ``copied_from``).
    Returns the (source, copy) pairs made."""
    out = Path(out)
    made = []
    for seed in seeds:
        dst = out / f"s{seed}"
        if dst.exists() and any(dst.iterdir()):
            continue  # the seed has its own run (finished or not): never replaced
        want = dataclasses.replace(cfg, seed=seed)
        best: tuple[int, Path] | None = None
        for src in _candidate_runs(sources, seed):
            state = load_checkpoint(src / CHECKPOINT_NAME)
            saved = TrainConfig.from_checkpoint(state["config"], source=str(src))
            done = int(state["iteration"])
            if (differing_fields(saved, want, NOT_SHAPING - {"seed", "eval_episodes"})
                    or _budget_problem(saved, done, want, finished=True)):
                continue
            if best is None or done > best[0]:
                best = (done, src)
        if best is None:
            continue
        tmp = out / f".s{seed}.copy.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.copytree(best[1], tmp, ignore=shutil.ignore_patterns(COPIED_NAME))
        atomic_write_text(tmp / COPIED_NAME, str(best[1].resolve()) + "\n")
        if dst.exists():
            dst.rmdir()  # empty (checked above)
        tmp.rename(dst)  # whole or not at all: a kill mid-copy leaves only the temp folder
        made.append((str(best[1]), str(dst)))
        log(f"  s{seed}: copied from {best[1]} (same config and seed, {best[0]} of {want.num_iterations} "
            "iterations)")
    return made


def _candidate_runs(sources: list[str | Path], seed: int) -> list[Path]:
    """Finished run folders of ``seed`` under ``sources`` (``SRC/s<seed>``, ``SRC/*/s<seed>``), in a fixed order."""
    found = []
    for src in map(Path, sources):
        for run in [src / f"s{seed}", *sorted(src.glob(f"*/s{seed}"))]:
            if (run / CHECKPOINT_NAME).exists() and (run / EVAL_NAME).exists() and run not in found:
                found.append(run)
    return found
