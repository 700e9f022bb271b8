"""``quadrace train|eval --nproc N``: start N ranks on this machine through torchrun's elastic launcher.

The ranks run ``python -m quadrace train ARGS`` (the same arguments without ``--nproc``) with torchrun's environment
(``WORLD_SIZE``, ``RANK``, ``MASTER_ADDR``/``PORT``); ``acmpc.ppo.Trainer`` joins the process group from it
(``acmpc.distributed``). Several machines: run torchrun yourself (docs/distributed.md).
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import warnings

from acmpc.config import TrainConfig
from quadrace import ConfigError


def check_nproc(nproc: int, cores: int | None = None) -> None:
    """Refuse nonsense (< 1, or > 4x the cores: each rank is one busy process); warn above the core count."""
    cores = cores or os.cpu_count() or 1
    if nproc < 1:
        raise ConfigError(f"--nproc must be >= 1, got {nproc}")
    if nproc > 4 * cores:
        raise ConfigError(f"--nproc {nproc} is more than 4x this machine's {cores} cores: every rank is a busy "
                          "process (use several machines, docs/distributed.md)")
    if nproc > cores:
        warnings.warn(f"--nproc {nproc} > {cores} cores: ranks will share cores and run slower", RuntimeWarning,
                      stacklevel=2)


def torchrun_command(nproc: int, max_restarts: int, cli_args: list[str], log_dir: str) -> list[str]:
    """``torchrun --standalone`` (one machine, a free port) running ``python -m quadrace CLI_ARGS`` per rank, its
    per-attempt folders under ``log_dir``. The ``--`` keeps torchrun's parser off CLI_ARGS: it would take ``--run``
    (``study table1``) for an abbreviation of its own ``--run-path`` and refuse it as ambiguous."""
    return [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}",
            f"--max-restarts={max_restarts}", f"--log-dir={log_dir}", "-m", "quadrace", "--", *cli_args]


def launch_ranks(nproc: int, max_restarts: int, cfg: TrainConfig | None, argv: list[str],
                 command: str = "train") -> int:
    """Run the ranks of ``quadrace COMMAND ARGV`` to the end; returns torchrun's exit code (non-zero when a rank
    failed: its error is above). ``cfg`` (training; None on --resume): checked to split over the ranks before
    anything starts."""
    check_nproc(nproc)
    if "LOCAL_RANK" in os.environ:
        raise ConfigError("this process is already a torchrun rank: drop --nproc (torchrun's --nproc_per_node "
                          "sets the ranks)")
    if cfg is not None:
        for name, total in (("drones", cfg.drones), ("minibatch_size", min(cfg.minibatch_size,
                                                                            cfg.samples_per_iteration))):
            if total % nproc:
                raise ConfigError(f"{name} = {total} does not split over --nproc {nproc}: use a multiple of {nproc}")
    env = dict(os.environ)
    env.setdefault("OMP_NUM_THREADS", "1")  # one intra-op thread per rank (docs/training.md, "Threads")
    return run_torchrun(nproc, max_restarts, [command, *argv], env=env).returncode


def run_torchrun(nproc: int, max_restarts: int, cli_args: list[str], **run_kw) -> subprocess.CompletedProcess:
    """``torchrun_command`` run to its end (``run_kw``: ``subprocess.run``'s). torchrun's own folders (attempt
    dirs, a failed rank's error file) go to a folder removed afterwards: left to itself torchrun leaves a
    /tmp/torchelastic_* folder per launch. A failed rank's error has been printed by then."""
    with tempfile.TemporaryDirectory(prefix="quadrace_torchrun_") as log_dir:
        return subprocess.run(torchrun_command(nproc, max_restarts, cli_args, log_dir), **run_kw)
