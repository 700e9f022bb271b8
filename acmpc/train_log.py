"""One run's logs: ``metrics.jsonl`` (strict JSON, one row per iteration), TensorBoard scalars and the progress
bar. Rows are built by the trainer (``acmpc.ppo``); this module only writes and shows them.

TensorBoard tags are the row keys in groups (``tb_tag``: ``reward_progress`` -> ``reward/progress``,
``kl`` -> ``ppo/kl``); ``metrics.jsonl`` keeps the plain keys. A fresh run also writes its hyperparameters (the
HPARAMS tab, with ``HPARAM_METRICS`` as its metrics), and ``write_final_eval`` the final eval at the last step."""

from __future__ import annotations

import math
import sys
import time
import warnings
from fnmatch import fnmatchcase
from functools import cache
from pathlib import Path
from typing import Any, TextIO

from acmpc.checkpoint import append_jsonl

#: what the progress bar shows: (label, row key, format)
PROGRESS_FIELDS = (("sps", "samples_per_s", ".0f"), ("ret", "return", ".1f"), ("succ", "success_rate", ".2f"),
                   ("gates", "gates_passed", ".1f"), ("lap", "best_lap_time", ".2f"), ("ent", "entropy", ".2f"),
                   ("kl", "kl", ".3f"), ("ev", "explained_variance", ".2f"))

#: TensorBoard group of each row key (shell patterns, first match wins); a key no pattern matches goes to
#: DEFAULT_GROUP, so nothing is dropped. Order matters where patterns overlap (``update_s`` / ``update_mpc_*``).
TAG_GROUPS = (
    ("perf", ("samples_per_s", "rollout_s", "update_s")),
    ("reward", ("reward_*",)),  # reward_mean and the per-term means reward_<term>
    ("mpc", ("mpc_*", "update_mpc_*", "costmap_*")),
    ("eval", ("select_*", "final_*")),  # the periodic selection eval; the eval after training (write_final_eval)
    ("ppo", ("pg_loss", "v_loss", "entropy", "entropy_collapse", "kl", "kl_*", "clipfrac", "lr", "epochs_run",
             "explained_variance", "ratio_*", "grad_norm*", "action_mean_saturated", "std_*")),
)
DEFAULT_GROUP = "train"  # the rollout's own numbers: return, success_rate, gates_passed, lap times, episodes, ...

#: row keys the HPARAMS tab shows beside a run's hyperparameters (their last values)
HPARAM_METRICS = ("select_success", "select_lap", "final_success", "final_lap", "success_rate", "best_lap_time")

#: final eval tags (``eval/final_<name>``) <- ``acmpc.evaluate`` summary keys
FINAL_EVAL_KEYS = {"final_success": "success_rate", "final_lap": "lap_time_mean", "final_gates": "gates_passed_mean",
                   "final_speed": "mean_speed", "final_return": "return_mean"}


@cache
def tb_tag(key: str) -> str:
    """``group/name``: the key under its group, less the group's own prefix (``reward_crash`` -> ``reward/crash``,
    ``mpc_solve_ms`` -> ``mpc/solve_ms``, ``select_success`` -> ``eval/select_success``)."""
    group = next((g for g, patterns in TAG_GROUPS if any(fnmatchcase(key, p) for p in patterns)), DEFAULT_GROUP)
    return f"{group}/{key.removeprefix(group + '_')}"


def hparam_values(fields: dict[str, Any]) -> dict[str, int | float | str]:
    """What the hparams plugin takes: numbers and strings as they are, anything else (None, bools, lists) as text."""
    return {k: v if isinstance(v, (int, float, str)) and not isinstance(v, bool) else str(v)
            for k, v in fields.items()}


def _add_scalars(writer, row: dict[str, Any], step: int) -> None:
    for k, v in row.items():
        if isinstance(v, float) and math.isfinite(v):
            writer.add_scalar(tb_tag(k), v, step)


def write_final_eval(out: Path | str, step: int, summary: dict[str, Any]) -> None:
    """The eval after training (an ``acmpc.evaluate`` summary) as ``eval/final_*`` at ``step`` (the run's samples),
    in an event file of its own. Call it once the eval is saved (``eval.json``): a run with one is not evaluated
    again at the same step, so the tags hold one point per budget the run was trained to."""
    from torch.utils.tensorboard import SummaryWriter

    with SummaryWriter(str(Path(out) / "tb")) as writer:
        _add_scalars(writer, {tag: summary.get(key) for tag, key in FINAL_EVAL_KEYS.items()}, step)


class TrainingLog:
    """``log = TrainingLog(out, samples_done, total, initial, show)``; ``log.write(row)`` per iteration (row
    ``samples`` = the TensorBoard step); ``log.warn(msg)``; ``log.close()``."""

    def __init__(self, out: Path, samples_done: int, total: int, initial: int, show: bool,
                 stream: TextIO | None = None, hparams: dict[str, Any] | None = None):
        """``stream`` (default stderr): a terminal gets the progress bar; anything else (a file, a pipe: ``make
        train > log``) one plain line about every 5 % of the run instead of ``\\r``-joined bar updates.
        ``hparams`` (the config's fields): written with the first row of a fresh run (``samples_done`` 0), not on
        a resume, whose event stream goes on from the first session's."""
        from tqdm import tqdm

        self.out, self.show = out, show
        self.stream = stream or sys.stderr
        self.lines = show and not self.stream.isatty()
        self.total, self.every = total, max(1, (total - initial) // 20)
        self._t0 = time.perf_counter()
        self._first = initial
        self._purge_step = samples_done + 1 if samples_done else None
        self._tb = None
        self._hparams = hparams if not samples_done else None
        self.bar = tqdm(total=total, initial=initial, disable=not show or self.lines, unit="it", dynamic_ncols=True,
                        file=self.stream)

    def tb(self):
        if self._tb is None:
            from torch.utils.tensorboard import SummaryWriter

            # purge_step (TB steps are samples): a resumed run first drops the events logged after its checkpoint
            self._tb = SummaryWriter(str(self.out / "tb"), purge_step=self._purge_step)
            if self._hparams is not None:
                self._write_hparams(self._tb, self._hparams)
        return self._tb

    @staticmethod
    def _write_hparams(writer, fields: dict[str, Any]) -> None:
        """The hparams plugin's experiment and session start, in this run's own event stream (unlike
        ``SummaryWriter.add_hparams``, which makes a run of its own): the HPARAMS tab then shows this run, live,
        with the last values of ``HPARAM_METRICS``."""
        from torch.utils.tensorboard.summary import hparams

        experiment, start, _end = hparams(hparam_values(fields), {tb_tag(k): 0.0 for k in HPARAM_METRICS})
        writer.file_writer.add_summary(experiment)
        writer.file_writer.add_summary(start)

    def write(self, row: dict[str, float]) -> None:
        append_jsonl(self.out / "metrics.jsonl", row)
        _add_scalars(self.tb(), row, row["samples"])
        self.bar.set_postfix({label: f"{row[key]:{fmt}}" for label, key, fmt in PROGRESS_FIELDS})
        self.bar.update(1)
        it = int(row["iteration"])
        if self.lines and ((it - self._first) % self.every == 0 or it == self.total):
            self.stream.write(self.line(row) + "\n")
            self.stream.flush()

    def line(self, row: dict[str, float]) -> str:
        """One plain progress line: iteration, samples, the bar's fields, elapsed and remaining time."""
        it, elapsed = int(row["iteration"]), time.perf_counter() - self._t0
        eta = elapsed / max(it - self._first, 1) * (self.total - it)
        fields = ", ".join(f"{label} {row[key]:{fmt}}" for label, key, fmt in PROGRESS_FIELDS)
        return (f"iteration {it}/{self.total} ({row['samples'] / 1e6:.2f} M samples): {fields}; "
                f"{elapsed / 60:.1f} min, ~{eta / 60:.1f} min left")

    def warn(self, msg: str) -> None:
        """On the progress bar (or the plain log), or as a RuntimeWarning when the trainer is quiet."""
        if self.show:
            self.bar.write(msg, file=self.stream)
        else:
            warnings.warn(msg, RuntimeWarning, stacklevel=3)

    def close(self) -> None:
        self.bar.close()
        if self._tb is not None:
            self._tb.flush()
