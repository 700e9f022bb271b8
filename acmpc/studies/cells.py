"""Bookkeeping shared by every study: one result file per study, resumed cell by cell, refused when it holds
another study or other settings; run folders checked before anything is flown."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from acmpc.checkpoint import atomic_write_text
from quadrace import ConfigError


def open_study(out: str | Path, name: str, settings: dict[str, Any], fresh: bool = False,
               **extra: Any) -> tuple[Path, dict[str, Any]]:
    """(path of ``out/<name>.json``, the result dict): the saved one if it is this study with these settings
    (resume), a new one if there is none or ``fresh``; another study / other settings -> ConfigError."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{name}.json"
    res: dict[str, Any] = {"study": name, "settings": settings, "cells": {}, **extra}
    if path.exists() and not fresh:
        try:
            old = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise ConfigError(f"{path}: not a study result ({exc}); use another --out or --fresh") from None
        if old.get("study", name) != name or old.get("settings") != json.loads(json.dumps(settings, default=str)):
            raise ConfigError(f"{path} holds a {old.get('study', name)} study with other settings "
                              f"({old.get('settings')}); use another --out, the same settings to resume, or --fresh")
        res = old
    return path, res


def save(path: Path, res: dict[str, Any]) -> None:
    atomic_write_text(path, json.dumps(res, indent=1, default=str))


def check_runs(runs: dict[str, str], agents: tuple[str, ...] = ("acmlp", "acmpc")) -> None:
    """Every key an agent name, every value an existing run folder."""
    for agent, folder in runs.items():
        if agent not in agents:
            raise ConfigError(f"--run {agent}=...: agents are {' and '.join(agents)}")
        if not Path(folder).is_dir():
            raise ConfigError(f"--run {agent}={folder}: no such run folder")
