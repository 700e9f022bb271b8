"""quadrace: agile quadrotor racing with Actor-Critic MPC in MuJoCo.

Conventions (SI units, world z-up, body FLU, quaternions w-x-y-z) are in docs/conventions.md.
"""

from pathlib import Path

__version__ = "0.1.0"

#: Folder with the MJCF drone asset, drone configs and track files.
ASSETS_DIR = Path(__file__).resolve().parent.parent / "assets"


class ConfigError(ValueError):
    """Bad user input (a file, a field or a value). The CLI prints it and exits non-zero."""
