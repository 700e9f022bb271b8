"""quadrace: agile quadrotor racing with Actor-Critic MPC in MuJoCo.

Conventions (SI units, world z-up, body FLU, quaternions w-x-y-z) are in docs/conventions.md.
"""

from pathlib import Path

__version__ = "0.1.0"

#: Folder with the MJCF drone asset, drone configs, track files and randomization profiles: ``assets/`` of the
#: checkout (editable install), or ``quadrace/assets`` inside an installed wheel.
_HERE = Path(__file__).resolve().parent
ASSETS_DIR = _HERE.parent / "assets" if (_HERE.parent / "assets" / "tracks").is_dir() else _HERE / "assets"


class ConfigError(ValueError):
    """Bad user input (a file, a field or a value). The CLI prints it and exits non-zero."""
