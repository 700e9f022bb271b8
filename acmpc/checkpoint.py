"""Atomic checkpoint/config/log writes: write to a temp file in the same folder, fsync, then rename.

A kill at any moment leaves either the old file or the new one, never a torn one.
"""

from __future__ import annotations

import io
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import torch
import yaml

from quadrace import ConfigError

SCHEMA = 1
CHECKPOINT_NAME = "checkpoint.pt"


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; a run folder is meant to be shared
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> None:
    buf = io.BytesIO()
    torch.save({"schema": SCHEMA, **payload}, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    if path.is_dir():
        path = path / CHECKPOINT_NAME
    if not path.exists():
        raise ConfigError(f"no checkpoint at {path} (is this a run folder made by `quadrace train`?)")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # a truncated or foreign file
        raise ConfigError(f"{path}: corrupt or unreadable checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(ckpt, dict) or ckpt.get("schema") != SCHEMA or "config" not in ckpt:
        raise ConfigError(f"{path}: not a quadrace checkpoint of schema {SCHEMA}")
    return ckpt


def save_config(path: str | Path, config: dict[str, Any]) -> None:
    atomic_write_text(path, yaml.safe_dump(config, sort_keys=False))


def append_jsonl(path: str | Path, row: dict[str, Any]) -> None:
    """One line per write (O_APPEND): a kill can at worst cut the last line, which readers skip."""
    with open(path, "a") as f:
        f.write(json.dumps(row) + "\n")
        f.flush()
