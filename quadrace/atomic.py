"""Atomic file writes: write to a temp file in the same folder, fsync, then rename over the target.

A kill at any moment leaves either the old file or the new one, never a torn one (a half-written PNG beside
finished JSON, a checkpoint cut in two). The temp file is ``.<name>.<random>.tmp`` in the target's folder (the
same file system, so the rename is atomic); ``acmpc.run_folder.remove_orphan_temps`` clears those a kill left.
"""

from __future__ import annotations

import io
import os
import tempfile
from pathlib import Path
from typing import Any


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


def save_figure(fig: Any, path: str | Path, **savefig_kwargs: Any) -> Path:
    """``fig.savefig`` atomically: the figure is rendered to memory, then written with ``atomic_write_bytes``.
    The format follows the suffix (PNG without one), and the file is written at exactly ``path`` (matplotlib
    itself would append ``.png`` to a path without a suffix)."""
    path = Path(path)
    buf = io.BytesIO()
    fig.savefig(buf, format=path.suffix[1:].lower() or "png", **savefig_kwargs)
    atomic_write_bytes(path, buf.getvalue())
    return path
