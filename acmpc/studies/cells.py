"""Bookkeeping shared by every study: one result file per study, resumed cell by cell, refused when it holds
another study or other settings; run folders checked before anything is flown."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from acmpc.checkpoint import atomic_write_text
from quadrace import ConfigError


def open_study(out: str | Path, name: str, settings: dict[str, Any], fresh: bool = False,
               **extra: Any) -> tuple[Path, dict[str, Any]]:
    """(path of ``out/<name>.json``, the result dict): the saved one if it is this study with these settings
    (resume), a new one if there is none or ``fresh``; another study / other settings -> ConfigError."""
    out = Path(out)
    check_no_other_study(out, name)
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


def check_no_other_study(out: Path, name: str) -> None:
    """``out`` must not hold another study's result file (``<study>.json`` with a ``study`` key): two studies in
    one folder would mix their cells, tables and run folders."""
    if not out.is_dir():
        return
    for f in sorted(out.glob("*.json")):
        try:
            other = json.loads(f.read_text()).get("study")
        except (ValueError, AttributeError):
            continue  # not a study result (any other JSON a user keeps there)
        if isinstance(other, str) and other != name and f.stem == other:
            raise ConfigError(f"{out} holds a {other} study ({f.name}); give the {name} study another --out")


def save(path: Path, res: dict[str, Any]) -> None:
    atomic_write_text(path, json.dumps(res, indent=1, default=str))


def check_runs(runs: Mapping[str, str | Sequence[str]], agents: tuple[str, ...] = ("acmlp", "acmpc")) -> None:
    """Every key an agent name, every value an existing run folder (or a list of them: one per seed)."""
    for agent, folders in run_lists(runs).items():
        if agent not in agents:
            raise ConfigError(f"--run {agent}=...: agents are {' and '.join(agents)}")
        for folder in folders:
            if not Path(folder).is_dir():
                raise ConfigError(f"--run {agent}={folder}: no such run folder")
        if len(set(map(_resolved, folders))) < len(folders):
            raise ConfigError(f"--run {agent}=...: the same run folder twice ({folders})")


def run_lists(runs: Mapping[str, str | Sequence[str]]) -> dict[str, list[str]]:
    """{agent: run folder or [folders]} -> {agent: [folders]} (several runs of one agent: its seeds)."""
    return {agent: [folders] if isinstance(folders, (str, Path)) else [str(f) for f in folders]
            for agent, folders in runs.items()}


def _resolved(folder: str | Path) -> str:
    return str(Path(folder).resolve())


def run_identity(folder: str | Path) -> dict[str, Any]:
    """What a cell of a trained run is measured on: the run folder (resolved), its track, seed and how many samples
    its checkpoint has seen. A cell is reused only while folder and samples match (``reusable``: a run trained on
    since is measured again)."""
    from acmpc.checkpoint import load_checkpoint

    ckpt = load_checkpoint(folder)
    return {"run": _resolved(folder), "track": ckpt["config"]["track"], "samples": int(ckpt.get("samples", 0)),
            "seed": ckpt["config"].get("seed")}


def study_runs(runs: Mapping[str, str | Sequence[str]]) -> tuple[dict[str, list[str]], dict[str, list[dict[str, Any]]]]:
    """The runs a study flies, checked: ({agent: [folders]}, {agent: [run_identity of each]}); the result file
    keeps ``{agent: [identity["run"]]}`` as its current runs (what its table is made of)."""
    check_runs(runs)
    lists = run_lists(runs)
    return lists, {agent: [run_identity(f) for f in folders] for agent, folders in lists.items()}


def current_runs(idents: dict[str, list[dict[str, Any]]]) -> dict[str, list[str]]:
    return {agent: [i["run"] for i in ids] for agent, ids in idents.items()}


def run_label(folder: str | Path) -> str:
    """A short name of a run folder for tables: its name, or ``NAME/best`` for a run's selected policy."""
    p = Path(folder).resolve()
    return f"{p.parent.name}/{p.name}" if p.name == "best" else p.name


def reusable(cell: dict[str, Any] | None, ident: dict[str, Any]) -> bool:
    """True if ``cell`` was measured on this run as it is now (same folder, same samples)."""
    return cell is not None and cell.get("run") == ident["run"] and cell.get("samples") == ident["samples"]
