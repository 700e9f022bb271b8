"""The C++ core (``csrc/diffmpc.cpp``), built at install time as the extension ``acmpc._diffmpc`` (pybind11).

Importing it needs no compiler and touches nothing outside the package. The bindings are typed: every array
must have the exact dtype (no silent conversion copies), be C-contiguous and have the shape the model and
(N, B) imply, else ``TypeError`` / ``ValueError`` names the argument; models are the enum ``Model``.
"""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path

SRC = Path(__file__).resolve().parent / "csrc" / "diffmpc.cpp"  # present in a checkout, not in a wheel
ABI_VERSION = 8

try:
    from acmpc import _diffmpc as core
except ImportError as exc:  # not built, or built for another Python / platform
    raise ImportError(
        f"quadrace's native MPC core (acmpc._diffmpc) cannot be loaded with Python "
        f"{sys.version.split()[0]} ({exc}). It is built when quadrace is installed: reinstall it "
        "(`make setup` in a checkout, or `pip install --force-reinstall quadrace`); building needs a C++17 "
        "compiler.") from None

if core.ABI_VERSION != ABI_VERSION:
    raise ImportError(f"{core.__file__}: native core ABI {core.ABI_VERSION}, this Python code needs "
                      f"{ABI_VERSION}: reinstall quadrace (`make setup`)")
if SRC.exists() and hashlib.sha256(SRC.read_bytes()).hexdigest() != core.SOURCE_SHA:
    # a checkout whose C++ changed since the last build: the old binary would silently run the old code
    raise ImportError(f"{core.__file__} was built from another version of {SRC}: rebuild it with `make setup` "
                      "(or `pip install -e .`)")

Model = core.Model


def model_enum(name: str) -> core.Model:
    """The native model of a name in ``acmpc.dynamics.MODELS``; unknown names raise ValueError."""
    try:
        return core.Model.__members__[name]
    except KeyError:
        raise ValueError(f"the native core has no model {name!r}; it has {sorted(core.Model.__members__)}") from None


def model_sizes(name: str) -> tuple[int, int]:
    """(nx, nu) of a model in the C++ table."""
    return tuple(core.model_sizes(model_enum(name)))
