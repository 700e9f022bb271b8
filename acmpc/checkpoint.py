"""Atomic checkpoint/config/log writes (``quadrace.atomic``: a temp file in the same folder, fsync, rename): a
kill at any moment leaves either the old file or the new one, never a torn one.

Checkpoints are data, never code. Schema 2: ``torch.save`` of
``{"schema": 2, "sha256": hex, "payload": uint8 tensor}`` where ``payload`` is itself a ``torch.save`` of the
training state with every numpy array stored as ``{"__ndarray__": its bytes as a uint8 tensor, "dtype",
"shape"}``; both levels are read with
``torch.load(weights_only=True)`` (tensors, numbers, strings, bytes, lists, dicts only: no pickled callables), and
the digest of ``payload`` is checked before it is unpacked, so a flipped byte is an error, not a silently
different network. Schema-1 files (numpy objects pickled as code) are refused; ``quadrace checkpoint upgrade RUN
--trust`` converts one you trust (it is the only place that unpickles one).
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import pickle
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

from quadrace import ConfigError
from quadrace.atomic import atomic_write_bytes, atomic_write_text  # noqa: F401  (the run folder's writers)

SCHEMA = 2
CHECKPOINT_NAME = "checkpoint.pt"
_ND = "__ndarray__"


def _bytes_tensor(data: bytes) -> torch.Tensor:
    """Raw bytes as a uint8 tensor (a type the weights-only loader always accepts)."""
    return torch.frombuffer(bytearray(data), dtype=torch.uint8) if data else torch.zeros(0, dtype=torch.uint8)


def to_plain(obj: Any) -> Any:
    """Numpy arrays / scalars -> types ``torch.load(weights_only=True)`` accepts (exact, any dtype but object)."""
    if isinstance(obj, np.ndarray):
        if obj.dtype.hasobject:
            raise TypeError("object arrays cannot be stored in a checkpoint")
        return {_ND: _bytes_tensor(np.ascontiguousarray(obj).tobytes()), "dtype": obj.dtype.str,
                "shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        return {k: to_plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(to_plain(v) for v in obj)
    return obj


def from_plain(obj: Any) -> Any:
    if isinstance(obj, dict):
        if _ND in obj:
            raw = obj[_ND].numpy().tobytes()
            return np.frombuffer(raw, dtype=np.dtype(obj["dtype"])).reshape(obj["shape"]).copy()
        return {k: from_plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(from_plain(v) for v in obj)
    return obj


def _torch_bytes(obj: Any) -> bytes:
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> None:
    inner = _torch_bytes(to_plain(payload))
    atomic_write_bytes(path, _torch_bytes({"schema": SCHEMA, "sha256": hashlib.sha256(inner).hexdigest(),
                                           "payload": _bytes_tensor(inner)}))


def checkpoint_path(path: str | Path) -> Path:
    """The checkpoint file of ``path`` (a run folder or the file itself); a missing one is a ConfigError."""
    path = Path(path)
    if path.is_dir():
        path = path / CHECKPOINT_NAME
    if not path.exists():
        raise ConfigError(f"no checkpoint at {path} (is this a run folder made by `quadrace train`?)")
    return path


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a schema-2 checkpoint as data (no code runs), verify its digest, return the training state."""
    path = checkpoint_path(path)
    if not zipfile.is_zipfile(path):  # torch.save writes a zip archive; anything else is torn or foreign
        raise ConfigError(f"{path}: corrupt or truncated checkpoint (not a torch archive)")
    try:
        outer = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:  # it needs pickled code to load: schema 1, or a crafted file
        raise ConfigError(f"{path}: refusing to load: the file holds pickled objects that would run code on "
                          "load. An old schema-1 checkpoint is like that; if it is your own "
                          f"run, convert it with `quadrace checkpoint upgrade {path.parent} --trust`") from None
    except Exception as exc:
        raise ConfigError(f"{path}: corrupt checkpoint ({type(exc).__name__}: {exc})") from None
    payload = outer.get("payload") if isinstance(outer, dict) else None
    if outer.get("schema") != SCHEMA or not (isinstance(payload, torch.Tensor) and payload.dtype == torch.uint8):
        found = outer.get("schema") if isinstance(outer, dict) else type(outer).__name__
        raise ConfigError(f"{path}: not a quadrace checkpoint of schema {SCHEMA} (found schema {found!r})")
    inner = payload.numpy().tobytes()
    if hashlib.sha256(inner).hexdigest() != outer.get("sha256"):
        raise ConfigError(f"{path}: checksum mismatch: the file was modified or damaged after it was written")
    try:
        ckpt = from_plain(torch.load(io.BytesIO(inner), map_location="cpu", weights_only=True))
    except Exception as exc:
        raise ConfigError(f"{path}: corrupt checkpoint payload ({type(exc).__name__}: {exc})") from None
    if not isinstance(ckpt, dict) or "config" not in ckpt:
        raise ConfigError(f"{path}: checkpoint has no training config")
    if not isinstance(ckpt["config"], dict):
        raise ConfigError(f"{path}: checkpoint key 'config' must be a mapping of config fields, got "
                          f"{type(ckpt['config']).__name__}")
    return ckpt


def upgrade_checkpoint(path: str | Path, trust: bool) -> Path:
    """Rewrite a schema-1 checkpoint (pickled numpy objects) as schema 2. Unpickling runs code from the file:
    only with ``trust`` (the user vouches for where the file came from). The old file is kept as ``.v1``."""
    path = checkpoint_path(path)
    if not trust:
        raise ConfigError(f"{path}: upgrading unpickles the old file, which can run code from it; "
                          "pass --trust if it is your own run")
    try:
        old = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:
        raise ConfigError(f"{path}: unreadable checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(old, dict) or old.get("schema") != 1 or "config" not in old:
        raise ConfigError(f"{path}: not a schema-1 quadrace checkpoint")
    backup = path.with_name(path.name + ".v1")
    os.replace(path, backup)
    save_checkpoint(path, {k: v for k, v in old.items() if k != "schema"})
    return backup


def save_config(path: str | Path, config: dict[str, Any]) -> None:
    atomic_write_text(path, yaml.safe_dump(config, sort_keys=False))


def _json_safe(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None  # strict JSON has no NaN / Infinity
    if isinstance(v, dict):
        return {k: _json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_safe(x) for x in v]
    return v


def append_jsonl(path: str | Path, row: dict[str, Any]) -> None:
    """One line per write (O_APPEND): a kill can at worst cut the last line, which readers skip.
    Strict JSON: NaN / inf are written as null."""
    with open(path, "a") as f:
        f.write(json.dumps(_json_safe(row), allow_nan=False) + "\n")
        f.flush()
