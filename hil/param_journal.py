"""PX4 parameters a flight changes, and putting them back.

Before ``fly`` changes a parameter it reads every value it will change and writes them to a restore file (the
journal) atomically, then sets the new values; when the flight ends it sets the old values back and removes the
file. If quadrace is killed in between, the file stays: the next ``fly`` on the same vehicle (same target kind and
system id) applies it before anything else, and ``quadrace fly --restore`` applies it on its own.

The journal lives in ``$QUADRACE_STATE_DIR`` (default ``~/.local/state/quadrace``), one file per target kind and
system id: ``px4_params_<target>_<sysid>.json`` = ``{"target", "system", "params": {NAME: old value}}``.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from quadrace import ConfigError


def state_dir() -> Path:
    return Path(os.environ.get("QUADRACE_STATE_DIR") or Path.home() / ".local" / "state" / "quadrace")


def journal_path(target: str, system: int) -> Path:
    return state_dir() / f"px4_params_{target}_{int(system)}.json"


def same_value(a: float, b: float) -> bool:
    return math.isclose(float(a), float(b), rel_tol=1e-6, abs_tol=1e-6)


@dataclass
class ParamChange:
    name: str
    old: float
    new: float

    def __str__(self) -> str:
        return f"{self.name} {self.old:g} -> {self.new:g}"


@dataclass
class ParamJournal:
    """The old values of the parameters one flight changes on one vehicle (``target`` kind, ``system`` id)."""

    target: str
    system: int
    params: dict[str, float] = field(default_factory=dict)

    @property
    def path(self) -> Path:
        return journal_path(self.target, self.system)

    def write(self) -> None:
        from acmpc.checkpoint import atomic_write_text

        self.path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.path, json.dumps({"target": self.target, "system": self.system,
                                                 "params": self.params}, indent=1) + "\n")

    def remove(self) -> None:
        self.path.unlink(missing_ok=True)

    @staticmethod
    def load(target: str, system: int) -> ParamJournal | None:
        """The journal a killed flight left for this vehicle, or None. A malformed file -> ConfigError naming it."""
        path = journal_path(target, system)
        if not path.exists():
            return None
        try:
            data = json.loads(path.read_text())
            params = {str(k): float(v) for k, v in data["params"].items()}
            if data["target"] != target or int(data["system"]) != int(system):
                raise ValueError(f"written for {data['target']} system {data['system']}")
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            raise ConfigError(f"{path}: not a readable PX4 parameter restore file ({exc}); check it, put the "
                              "values back by hand and delete it") from None
        if not all(math.isfinite(v) for v in params.values()):
            raise ConfigError(f"{path}: field 'params' holds a non-finite value: {params}")
        return ParamJournal(target, int(system), params)


def plan_changes(wanted: dict[str, float | int], read: Any) -> list[ParamChange]:
    """``read(name) -> current value``: the changes ``wanted`` needs (names whose value differs)."""
    changes = []
    for name, new in wanted.items():
        old = float(read(name))
        if not same_value(old, new):
            changes.append(ParamChange(name, old, float(new)))
    return changes


def apply_changes(changes: list[ParamChange], journal: ParamJournal | None, write: Any) -> None:
    """Record each old value in ``journal`` (written before the change is sent), then ``write(name, new)``."""
    for ch in changes:
        if journal is not None and ch.name not in journal.params:
            journal.params[ch.name] = ch.old
            journal.write()
        write(ch.name, ch.new)


def restore(journal: ParamJournal, write: Any, read: Any) -> list[str]:
    """Put every journaled value back (``write``), check it (``read``), remove the file when all match; returns
    the names that could not be restored (the file is then kept)."""
    failed = []
    for name, old in journal.params.items():
        try:
            write(name, old)
            if not same_value(read(name), old):
                failed.append(name)
        except Exception as exc:  # noqa: BLE001 - every parameter gets its try; the file keeps what failed
            failed.append(f"{name} ({exc})")
    if not failed:
        journal.remove()
    return failed
