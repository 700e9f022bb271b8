"""A training run's folder: what may change on resume, and the folder checks and clean-ups around a kill.

Layout: ``config.yaml``, ``checkpoint.pt`` (``acmpc.checkpoint``), ``metrics.jsonl``, ``tb/`` (see ``acmpc.ppo``).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

from acmpc.checkpoint import CHECKPOINT_NAME, atomic_write_text
from acmpc.config import TrainConfig
from quadrace import ConfigError

RESUMABLE = ("iterations", "total_samples", "threads", "eval_episodes", "checkpoint_every",
             "select_every")  # may change on resume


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


def check_new_run_folder(out: Path) -> None:
    """A new run must not write into a folder holding another run's checkpoint or logs."""
    if (out / CHECKPOINT_NAME).exists():
        raise ConfigError(f"run folder {out} already holds a checkpoint: continue it with "
                          f"`--resume {out}` or pick another --out")
    if any((out / name).exists() for name in ("metrics.jsonl", "tb")):
        raise ConfigError(f"run folder {out} holds logs of another run but no checkpoint (killed before "
                          "its first checkpoint?): remove it or pick another --out")


def remove_orphan_temps(out: Path) -> None:
    """Temp files of writes cut by a kill (``atomic_write_bytes`` renames only complete ones)."""
    if out.is_dir():
        for tmp in out.glob(".*.tmp"):
            tmp.unlink(missing_ok=True)


def last_good_message(out: Path) -> str:
    """What a divergence message says about resuming."""
    ck = out / CHECKPOINT_NAME
    if ck.exists():
        return f"The last good checkpoint is {ck} (resume with --resume {out})"
    return "No checkpoint was written yet (it diverged before the first one); nothing to resume"


def truncate_metrics(out: Path, iteration: int) -> None:
    """Drop metrics rows written after the checkpoint's ``iteration`` (a killed run logs up to
    checkpoint_every - 1 more), so the resumed run's log has each iteration once. Unparseable (cut) lines
    are dropped too."""
    path = out / "metrics.jsonl"
    if not path.exists():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            if json.loads(line)["iteration"] <= iteration:
                keep.append(line)
        except (ValueError, KeyError):
            continue
    atomic_write_text(path, "".join(k + "\n" for k in keep))
