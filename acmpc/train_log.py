"""One run's logs: ``metrics.jsonl`` (strict JSON, one row per iteration), TensorBoard scalars and the progress
bar. Rows are built by the trainer (``acmpc.ppo``); this module only writes and shows them."""

from __future__ import annotations

import math
import warnings
from pathlib import Path

from acmpc.checkpoint import append_jsonl

#: what the progress bar shows: (label, row key, format)
PROGRESS_FIELDS = (("sps", "samples_per_s", ".0f"), ("ret", "return", ".1f"), ("succ", "success_rate", ".2f"),
                   ("gates", "gates_passed", ".1f"), ("lap", "best_lap_time", ".2f"), ("ent", "entropy", ".2f"),
                   ("kl", "kl", ".3f"), ("ev", "explained_variance", ".2f"))


class TrainingLog:
    """``log = TrainingLog(out, samples_done, total, initial, show)``; ``log.write(row)`` per iteration (row
    ``samples`` = the TensorBoard step); ``log.warn(msg)``; ``log.close()``."""

    def __init__(self, out: Path, samples_done: int, total: int, initial: int, show: bool):
        from tqdm import tqdm

        self.out, self.show = out, show
        self._purge_step = samples_done + 1 if samples_done else None
        self._tb = None
        self.bar = tqdm(total=total, initial=initial, disable=not show, unit="it", dynamic_ncols=True)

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

    def warn(self, msg: str) -> None:
        """On the progress bar, or as a RuntimeWarning when the trainer is quiet."""
        if self.show:
            self.bar.write(msg)
        else:
            warnings.warn(msg, RuntimeWarning, stacklevel=3)

    def close(self) -> None:
        self.bar.close()
        if self._tb is not None:
            self._tb.flush()
