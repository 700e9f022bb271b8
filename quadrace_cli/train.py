"""``quadrace train`` (one run or several seeds) and ``quadrace checkpoint upgrade``."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from quadrace import ConfigError
from quadrace.command_support import OutFolder, argv_from_params, dataclass_options, friendly_errors, int_list


def train_config_options(fn):
    """One click option per ``TrainConfig`` field (``acmpc/config.py``), built by ``dataclass_options``. Every
    option defaults to None = "not given", so a ``--config`` file or a resumed checkpoint is only overridden by what
    the command line names."""
    from acmpc.config import TrainConfig

    return dataclass_options(TrainConfig, unset_defaults=True)(fn)


@click.command()
@train_config_options
@click.option("--out", type=OutFolder(), default=None, help="run folder [runs/<track>_<agent>_s<seed>]")
@click.option("--resume", default=None, help="continue the run in this folder from its last checkpoint")
@click.option("--config", "config_file", default=None,
              help="TrainConfig fields: a YAML path, or a built-in config's name (configs/<name>.yaml, "
              "e.g. circle_quick)")
@click.option("--seeds", default=None, help="train one run per seed, e.g. 0,1,2, into OUT/s<seed> and report "
              "the spread (OUT/seeds.md); re-run to resume")
@click.option("--jobs", type=click.IntRange(1, 1024), default=1, show_default=True,
              help="with --seeds: seeds trained in parallel "
              "processes (one torch thread each)")
@click.option("--nproc", type=int, default=1, show_default=True,
              help="data-parallel ranks on this machine (torchrun, Gloo; --drones and --minibatch are the totals "
                   "over the ranks); several machines: docs/distributed.md")
@click.option("--max-restarts", type=click.IntRange(0, 100), default=0, show_default=True,
              help="with --nproc: torchrun restarts the ranks after a failure, resuming from the last checkpoint")
@friendly_errors
def train(out, resume, config_file, seeds, jobs, nproc, max_restarts, **flags) -> None:
    """Train an AC-MPC or AC-MLP racing policy with PPO (progress bar, TensorBoard, atomic checkpoints)."""
    from acmpc.config import TrainConfig
    from acmpc.distributed import shutdown
    from acmpc.evaluate import config_with_overrides, evaluate, format_summary
    from acmpc.ppo import Trainer, TrainingDiverged

    base = TrainConfig.from_yaml(config_file) if config_file else TrainConfig()
    cfg = config_with_overrides(base, **flags)  # flags: the TrainConfig fields the command line named
    asked = {k: v for k, v in flags.items() if v is not None}  # what a resume must honour or refuse
    if resume and config_file:
        raise ConfigError("--resume takes its settings from the checkpoint; --config cannot be combined with it")
    if seeds is not None:
        if nproc != 1:
            raise ConfigError("--seeds trains independent runs (--jobs for parallel ones); --nproc cannot be added")
        _train_seeds(cfg, seeds, out, resume, jobs)
        return
    if nproc != 1 or max_restarts:
        from acmpc.launch import launch_ranks

        sys.exit(launch_ranks(nproc, max_restarts, cfg if not resume else None,
                              argv_from_params(click.get_current_context(), skip=("nproc", "max_restarts"))))
    if resume:
        if not Path(resume).is_dir():
            raise ConfigError(f"--resume: run folder not found: {resume}")
        run_dir = resume
    else:
        run_dir = out or f"runs/{_track_stem(cfg.track)}_{cfg.agent}_s{cfg.seed}"
    trainer = Trainer(cfg, run_dir, resume=bool(resume), changes=asked if resume else None)
    cfg = trainer.cfg
    if not trainer.ctx.is_main:  # a torchrun rank: train in step with rank 0, which alone reports and evaluates
        trainer.train()
        shutdown(trainer.ctx)
        return
    ranks = f" over {trainer.ctx.world} ranks" if trainer.ctx.active else ""
    click.echo(f"training {cfg.agent} on '{cfg.track}' ({cfg.aero_model}): {cfg.num_iterations} iterations x "
               f"{cfg.samples_per_iteration} samples, {cfg.drones} drones{ranks} -> {run_dir}")
    finished_before = bool(resume) and trainer.iteration >= cfg.num_iterations
    try:
        trainer.train()
    except TrainingDiverged as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(1)
    shutdown(trainer.ctx)  # the other ranks are done; the eval below is rank 0's alone
    last = trainer.history[-1] if trainer.history else {}
    if last:
        click.echo(f"done: {trainer.samples} samples, last iteration {last['samples_per_s']:.0f} samples/s, "
                   f"success {last['success_rate']:.2f}, return {last['return']:.2f}")
    best = trainer.best_selection
    if best is not None:
        from acmpc.checkpoint_selection import BEST_DIR, selection_world

        lap = f", lap {best['lap']:.2f} s" if best["lap"] == best["lap"] else ""
        click.echo(f"best policy: iteration {best['iteration']} ({best['samples'] / 1e6:.2f} M samples), success "
                   f"{best['success']:.2f}{lap} on {selection_world(cfg)} -> {run_dir}/{BEST_DIR} "
                   f"(quadrace eval {run_dir}/{BEST_DIR} --matrix)")
    if cfg.eval_episodes and finished_before and Path(run_dir, "eval.json").exists():
        click.echo(f"the run was already complete; its eval is {run_dir}/eval.json (re-run it with `quadrace eval`)")
    elif cfg.eval_episodes:
        from acmpc.checkpoint import atomic_write_text
        from acmpc.checkpoint_selection import shipped_policy
        from acmpc.train_log import write_final_eval

        policy = shipped_policy(run_dir, trainer.cfg)  # RUN/best when the run selects: never a late collapse
        summary = evaluate(policy, episodes=cfg.eval_episodes)
        atomic_write_text(f"{run_dir}/eval.json", json.dumps(summary, indent=1))
        write_final_eval(run_dir, trainer.samples, summary)  # TensorBoard eval/final_*, after eval.json (see there)
        click.echo(format_summary(summary))


def _train_seeds(cfg, seeds: str, out: str | None, resume: str | None, jobs: int) -> None:
    from acmpc.seeds import format_table, train_seeds

    seed_list = int_list(seeds, "--seeds", lo=0, hi=2**32 - 1)
    if len(set(seed_list)) != len(seed_list) or min(seed_list) < 0:
        raise ConfigError(f"--seeds must be distinct non-negative integers, got {seeds!r}")
    if jobs < 1:
        raise ConfigError(f"--jobs must be >= 1, got {jobs}")
    if resume:
        raise ConfigError("--seeds resumes by itself: run the same command with the same --out again")
    folder = out or f"runs/{_track_stem(cfg.track)}_{cfg.agent}_seeds"
    click.echo(f"training {cfg.agent} on '{cfg.track}' for seeds {seed_list} ({jobs} at a time) -> {folder}")
    result = train_seeds(cfg, seed_list, folder, jobs=jobs)
    click.echo(format_table(result))
    click.echo(f"written: {folder}/seeds.md, {folder}/seeds.json")


def _track_stem(track: str) -> str:
    return Path(track).stem


@click.group()
def checkpoint() -> None:
    """Checkpoint files (data only: see acmpc/checkpoint.py)."""


@checkpoint.command("upgrade")
@click.argument("run")
@click.option("--trust", is_flag=True, help="I trust this file: unpickling an old checkpoint can run code from it")
@friendly_errors
def checkpoint_upgrade(run: str, trust: bool) -> None:
    """Convert an old schema-1 checkpoint to the data-only schema 2 (old file kept .v1)."""
    from acmpc.checkpoint import upgrade_checkpoint

    backup = upgrade_checkpoint(run, trust)
    click.echo(f"upgraded {run} (old file kept as {backup})")

