"""Build (once, on first use) and load the C++ core ``csrc/diffmpc.cpp`` with ctypes.

No torch headers or build step in pip: ``g++`` compiles one file (~2-5 s) into a cache folder keyed by the
source hash and compiler flags (``$ACMPC_CACHE`` or ``$XDG_CACHE_HOME/quadrace/acmpc``, falling back to a
temp folder), written atomically so concurrent first imports are safe. ``CXX`` picks the compiler.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import subprocess
import tempfile
from pathlib import Path

SRC = Path(__file__).resolve().parent / "csrc" / "diffmpc.cpp"
ABI_VERSION = 5
# -march=native: the library is built on the machine that runs it (cache key includes the CPU)
FLAGS = ["-O3", "-march=native", "-std=c++17", "-shared", "-fPIC", "-fno-math-errno"]

_lib: ctypes.CDLL | None = None


def _cpu_tag() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return hashlib.sha1(line.encode()).hexdigest()[:8]
    except OSError:
        pass
    return platform.machine()


def _cache_dir() -> Path:
    env = os.environ.get("ACMPC_CACHE")
    if env:
        return Path(env)
    base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
    return base / "quadrace" / "acmpc"


def _build(out: Path, cxx: str) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=out.parent)
    os.close(fd)
    try:
        cmd = [cxx, *FLAGS, str(SRC), "-o", tmp]
        res = subprocess.run(cmd, capture_output=True, text=True)
        if res.returncode != 0:
            raise RuntimeError(f"building the MPC core failed: {' '.join(cmd)}\n{res.stderr[-4000:]}")
        os.replace(tmp, out)  # atomic: a concurrent builder just overwrites an identical file
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def lib() -> ctypes.CDLL:
    """The loaded library (built if needed)."""
    global _lib
    if _lib is not None:
        return _lib
    cxx = os.environ.get("CXX", "g++")
    key = hashlib.sha1(SRC.read_bytes() + " ".join([cxx, *FLAGS, _cpu_tag()]).encode()).hexdigest()[:16]
    name = f"diffmpc_{key}.so"
    path = _cache_dir() / name
    if not path.exists():
        try:
            _build(path, cxx)
        except OSError:  # read-only cache: build in a temp folder
            path = Path(tempfile.gettempdir()) / f"acmpc-{os.getuid()}" / name
            if not path.exists():
                _build(path, cxx)
    L = ctypes.CDLL(str(path))
    if L.acmpc_abi_version() != ABI_VERSION:
        raise RuntimeError(f"{path}: ABI {L.acmpc_abi_version()} != {ABI_VERSION}")
    vp, i32 = ctypes.c_void_p, ctypes.c_int
    for fn in (L.acmpc_solve_f64, L.acmpc_solve_f32):
        fn.argtypes = [i32, vp, vp, i32, i32, vp, vp, i32, vp, vp, vp, vp, vp, vp, vp, vp, vp, vp, vp]
        fn.restype = i32  # 0 ok, -1 unknown model id
    for fn in (L.acmpc_backward_f64, L.acmpc_backward_f32):
        fn.argtypes = [i32, vp, i32, i32, vp, vp, vp, i32, vp, vp, vp, vp, vp, i32, vp, vp, vp]
        fn.restype = i32
    L.acmpc_dynamics.argtypes = [i32, vp, i32, vp, vp, vp, vp, vp, vp]
    L.acmpc_dynamics.restype = i32
    L.acmpc_model_nx.argtypes = L.acmpc_model_nu.argtypes = [i32]
    L.acmpc_model_nx.restype = L.acmpc_model_nu.restype = i32
    _lib = L
    return L


def check(rc: int, what: str, model: int) -> None:
    """Raise on a native entry point's error code (today only: unknown model id)."""
    if rc != 0:
        raise ValueError(f"{what}: the native core has no model with id {model} (rc {rc})")


def model_sizes(model: int) -> tuple[int, int]:
    """(nx, nu) of a model id in the C++ table; (-1, -1) if unknown."""
    L = lib()
    return L.acmpc_model_nx(model), L.acmpc_model_nu(model)
