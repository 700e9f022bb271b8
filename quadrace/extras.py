"""Optional features and the extra that installs each: a missing one is a one-line error naming the
``pip install 'quadrace[EXTRA]'`` to run (``MissingExtra``: a ``ConfigError``, so the CLI prints it and exits 2,
and an ``ImportError``, so code that probes for a feature still sees what it expects).

The base install trains, evaluates, benchmarks, exports and replays; flight on PX4 needs ``[fly]`` (MAVLink,
MAVSDK, ULog), a real vehicle ``[real]`` (motion capture, its filter, a serial link), videos ``[video]``, the
planner ``[baselines]``, Stable-Baselines3 ``[sb3]``; ``[all]`` is every one of them (pyproject.toml).
"""

from __future__ import annotations

import importlib
from types import ModuleType

from quadrace import ConfigError

#: the extra that installs each optional top-level module, and that module's PyPI name
EXTRAS = {"pymavlink": ("fly", "pymavlink"), "mavsdk": ("fly", "mavsdk"), "pyulog": ("fly", "pyulog"),
          "filterpy": ("real", "filterpy"), "motioncapture": ("real", "motioncapture"), "serial": ("real", "pyserial"),
          "imageio": ("video", "imageio"), "imageio_ffmpeg": ("video", "imageio-ffmpeg"),
          "casadi": ("baselines", "casadi"), "stable_baselines3": ("sb3", "stable-baselines3")}


class MissingExtra(ConfigError, ImportError):
    """An optional package is not installed; the message names the extra that installs it."""


def install_hint(module: str) -> str:
    extra, package = EXTRAS[module.split(".")[0]]
    return f"pip install 'quadrace[{extra}]' (or pip install {package})"


def import_extra(module: str, feature: str) -> ModuleType:
    """``importlib.import_module(module)``, or ``MissingExtra`` naming ``feature`` and the extra to install."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        top = module.split(".")[0]
        if exc.name is not None and exc.name.split(".")[0] != top:
            raise  # the package is there but broken inside: its own error says more
        raise MissingExtra(f"{feature} needs the optional package '{EXTRAS[top][1]}', which is not installed: "
                           f"{install_hint(module)}") from None
