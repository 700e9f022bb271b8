"""The policy file: data only (a zip of a JSON manifest and ``.npy`` weight arrays), sealed by a sha256.

Layout (schema 3)::

    manifest.json          the manifest (hil/export.py documents its fields); ``sha256`` seals everything
    weights/<name>.npy     one array per state-dict entry of the network, read with ``allow_pickle=False``

Nothing in the file is executed: the network is rebuilt from the manifest's ``network`` block by quadrace's own
classes and the arrays are copied into it. ``sha256`` is computed over the manifest (without that field, as
canonical JSON) and every array (name, dtype, shape, bytes, in name order), and checked before anything is used,
so a flipped byte or an edited field (task, MPC settings, normalization, action bounds) is refused. It is an
integrity check, not a signature: whoever writes a file can seal it (docs/hil.md, "What a policy file can do").
Schema 2 (TorchScript, code that runs at load) is refused: re-export it with ``quadrace export``.
"""

from __future__ import annotations

import hashlib
import io
import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from quadrace import ConfigError

SCHEMA_VERSION = 3
MANIFEST_NAME = "manifest.json"
WEIGHTS_DIR = "weights/"
MAX_ARRAYS, MAX_ARRAY_BYTES, MAX_MANIFEST_BYTES = 256, 64 * 2**20, 4 * 2**20
MAX_TOTAL_BYTES = 256 * 2**20  # all weight arrays together, decompressed (a 4096-wide layer is 64 MiB in float32)
MAX_JSON_DEPTH = 64  # nesting of the manifest (deeper JSON would end in a RecursionError)
_DTYPES = ("<f4", "<f8")


def seal(manifest: dict[str, Any], weights: dict[str, np.ndarray]) -> str:
    """The sha256 over the manifest (less its ``sha256``) and the arrays."""
    h = hashlib.sha256()
    body = {k: v for k, v in manifest.items() if k != "sha256"}
    h.update(json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False).encode())
    for name in sorted(weights):
        a = np.ascontiguousarray(weights[name])
        h.update(f"\0{name}\0{a.dtype.str}\0{list(a.shape)}\0".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def write_policy_file(path: str | Path, manifest: dict[str, Any], weights: dict[str, np.ndarray]) -> Path:
    """Seal and write atomically (a temp file in the same folder, then rename)."""
    for name, a in weights.items():
        if not name.replace(".", "").replace("_", "").isalnum() or a.dtype.str not in _DTYPES:
            raise ConfigError(f"weight {name!r} ({a.dtype}): names are dotted identifiers, dtypes float32/64")
    manifest = {**manifest, "schema": SCHEMA_VERSION}
    manifest["sha256"] = seal(manifest, weights)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zf.writestr(MANIFEST_NAME, json.dumps(manifest, indent=1, allow_nan=False))
        for name in sorted(weights):
            buf = io.BytesIO()
            np.save(buf, np.ascontiguousarray(weights[name]), allow_pickle=False)
            zf.writestr(f"{WEIGHTS_DIR}{name}.npy", buf.getvalue())
    tmp.replace(path)
    return path


def _open(path: Path) -> zipfile.ZipFile:
    if not path.exists():
        raise ConfigError(f"policy file not found: {path}")
    if not path.is_file():
        raise ConfigError(f"policy file {path} is not a regular file")
    try:
        return zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as exc:
        raise ConfigError(f"{path}: corrupt or not a policy export ({exc})") from None


def read_manifest(path: str | Path) -> dict[str, Any]:
    """The manifest alone (not verified against the weights; ``read_policy_file`` does that)."""
    path = Path(path)
    with _open(path) as zf:
        return _manifest(zf, path)


def _manifest(zf: zipfile.ZipFile, path: Path) -> dict[str, Any]:
    names = zf.namelist()
    if MANIFEST_NAME not in names:
        if any(n.endswith("/extra/quadrace_policy.json") for n in names):
            raise ConfigError(f"{path}: export schema 2 (TorchScript: code that runs when loaded) is not "
                              f"supported any more (this quadrace reads schema {SCHEMA_VERSION}); re-export the run "
                              "with `quadrace export RUN`")
        raise ConfigError(f"{path}: not a quadrace policy export (no {MANIFEST_NAME} inside)")
    info = zf.getinfo(MANIFEST_NAME)
    if info.file_size > MAX_MANIFEST_BYTES:
        raise ConfigError(f"{path}: manifest of {info.file_size} bytes is too large")
    try:
        raw = zf.read(MANIFEST_NAME)
        if _json_depth(raw) > MAX_JSON_DEPTH:
            raise ConfigError(f"{path}: manifest nested deeper than {MAX_JSON_DEPTH} levels (not written by quadrace)")
        manifest = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError, zipfile.BadZipFile, OSError, RecursionError) as exc:
        raise ConfigError(f"{path}: corrupt manifest ({type(exc).__name__}: {exc})") from None
    if not isinstance(manifest, dict) or manifest.get("schema") != SCHEMA_VERSION:
        got = manifest.get("schema") if isinstance(manifest, dict) else manifest
        raise ConfigError(f"{path}: export schema {got!r} is not supported (this quadrace reads schema "
                          f"{SCHEMA_VERSION}); re-export with `quadrace export`")
    return manifest


def _json_depth(raw: bytes) -> int:
    """Deepest bracket nesting of a JSON text (brackets inside strings do not count); linear, never recursive."""
    depth = deepest = 0
    in_str = escaped = False
    for ch in raw:
        if in_str:
            if escaped:
                escaped = False
            elif ch == 0x5C:  # backslash
                escaped = True
            elif ch == 0x22:  # quote
                in_str = False
        elif ch == 0x22:
            in_str = True
        elif ch in (0x5B, 0x7B):  # [ {
            depth += 1
            deepest = max(deepest, depth)
        elif ch in (0x5D, 0x7D):
            depth -= 1
    return deepest


def _check_npy_header(zf: zipfile.ZipFile, info: zipfile.ZipInfo, path: Path, name: str) -> None:
    """Before an array is unpacked: its header parses, names a float dtype, and its shape accounts for exactly
    the member's declared size (a huge shape or a size that lies is refused without allocating anything)."""
    from numpy.lib import format as npy

    try:
        with zf.open(info) as fp:
            version = npy.read_magic(fp)
            if version == (1, 0):
                shape, _, dtype = npy.read_array_header_1_0(fp)
            elif version in ((2, 0), (3, 0)):
                shape, _, dtype = npy.read_array_header_2_0(fp)
            else:
                raise ValueError(f"npy format version {version}")
            header_len = fp.tell()
    except (ValueError, OverflowError, SyntaxError, TypeError, OSError, EOFError, zipfile.BadZipFile) as exc:
        raise ConfigError(f"{path}: corrupt weight array {name} (bad npy header: {exc})") from None
    if dtype.str not in _DTYPES:
        raise ConfigError(f"{path}: weight {name} has dtype {dtype} (float32/float64 only)")
    count = 1
    for n in shape:
        count *= int(n)
    if count * dtype.itemsize != info.file_size - header_len:
        raise ConfigError(f"{path}: weight {name}: header shape {shape} does not match its "
                          f"{info.file_size - header_len} data bytes")


def read_policy_file(path: str | Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Manifest and arrays, after the seal is verified. Arrays are float32/float64, never objects.

    Nothing is unpacked before the zip's declared sizes pass: each array at most MAX_ARRAY_BYTES, all of them
    at most MAX_TOTAL_BYTES (a zip bomb is refused from its directory), and each npy header agrees with its size."""
    path = Path(path)
    with _open(path) as zf:
        manifest = _manifest(zf, path)
        members = [i for i in zf.infolist() if i.filename.startswith(WEIGHTS_DIR)]
        if len(members) > MAX_ARRAYS:
            raise ConfigError(f"{path}: {len(members)} weight arrays (at most {MAX_ARRAYS})")
        for info in members:
            if not info.filename.endswith(".npy") or info.file_size > MAX_ARRAY_BYTES:
                raise ConfigError(f"{path}: unexpected member {info.filename} ({info.file_size} bytes; weight arrays "
                                  f"are .npy files of at most {MAX_ARRAY_BYTES // 2**20} MiB)")
        total = sum(i.file_size for i in members)
        if total > MAX_TOTAL_BYTES:
            raise ConfigError(f"{path}: weight arrays of {total / 2**20:.0f} MiB in all when unpacked (at most "
                              f"{MAX_TOTAL_BYTES // 2**20} MiB)")
        weights = {}
        for info in members:
            name = info.filename[len(WEIGHTS_DIR):]
            _check_npy_header(zf, info, path, name)
            try:
                a = np.load(io.BytesIO(zf.read(info)), allow_pickle=False)
            except (ValueError, OverflowError, OSError, zipfile.BadZipFile, EOFError) as exc:
                raise ConfigError(f"{path}: corrupt weight array {name} ({exc})") from None
            if a.dtype.str not in _DTYPES:
                raise ConfigError(f"{path}: weight {name} has dtype {a.dtype} (float32/float64 only)")
            weights[name[:-4]] = a
    try:
        sealed = seal(manifest, weights)
    except ValueError:  # json.loads accepts NaN / Infinity, the seal (strict JSON) does not
        raise ConfigError(f"{path}: the manifest holds NaN or Infinity (not written by quadrace)") from None
    if manifest.get("sha256") != sealed:
        raise ConfigError(f"{path}: checksum mismatch: the manifest or the weights were changed or damaged after "
                          "export (re-export the run)")
    return manifest, weights
