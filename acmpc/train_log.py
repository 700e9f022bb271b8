"""One run's logs: ``metrics.jsonl`` (strict JSON, one row per iteration), TensorBoard scalars and the progress
bar. Rows are built by the trainer (``acmpc.ppo``); this module only writes and shows them."""

from __future__ import annotations

import math
import sys
import time
import warnings
from pathlib import Path
from typing import TextIO

from acmpc.checkpoint import append_jsonl

#: what the progress bar shows: (label, row key, format)
PROGRESS_FIELDS = (("sps", "samples_per_s", ".0f"), ("ret", "return", ".1f"), ("succ", "success_rate", ".2f"),
                   ("gates", "gates_passed", ".1f"), ("lap", "best_lap_time", ".2f"), ("ent", "entropy", ".2f"),
                   ("kl", "kl", ".3f"), ("ev", "explained_variance", ".2f"))


class TrainingLog:
    """``log = TrainingLog(out, samples_done, total, initial, show)``; ``log.write(row)`` per iteration (row
    ``samples`` = the TensorBoard step); ``log.warn(msg)``; ``log.close()``."""

    def __init__(self, out: Path, samples_done: int, total: int, initial: int, show: bool,
                 stream: TextIO | None = None):
        """``stream`` (default stderr): a terminal gets the progress bar; anything else (a file, a pipe: ``make
        train > log``) one plain line about every 5 % of the run instead of ``\\r``-joined bar updates."""
        from tqdm import tqdm

        self.out, self.show = out, show
        self.stream = stream or sys.stderr
        self.lines = show and not self.stream.isatty()
        self.total, self.every = total, max(1, (total - initial) // 20)
        self._t0 = time.perf_counter()
        self._first = initial
        self._purge_step = samples_done + 1 if samples_done else None
        self._tb = None
        self.bar = tqdm(total=total, initial=initial, disable=not show or self.lines, unit="it", dynamic_ncols=True,
                        file=self.stream)

    def tb(self):
        if self._tb is None:
            from torch.utils.tensorboard import SummaryWriter

            # purge_step (TB steps are samples): a resumed run first drops the events logged after its checkpoint
            self._tb = SummaryWriter(str(self.out / "tb"), purge_step=self._purge_step)
        return self._tb

    def write(self, row: dict[str, float]) -> None:
        append_jsonl(self.out / "metrics.jsonl", row)
        for k, v in row.items():
            if isinstance(v, float) and math.isfinite(v):
                self.tb().add_scalar(k, v, row["samples"])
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
