"""quadrace: agile quadrotor racing with Actor-Critic MPC in MuJoCo.

Conventions (SI units, world z-up, body FLU, quaternions w-x-y-z) are in docs/conventions.md.
"""

from pathlib import Path

__version__ = "0.1.0"


def data_dir(package_dir: Path, name: str, probe: str) -> Path:
    """A user-facing data folder: the checkout's top-level ``name/`` (editable install; ``probe`` is a path in it
    that proves it is ours), else the copy an installed wheel carries inside ``package_dir``."""
    top = package_dir.parent / name
    return top if (top / probe).exists() else package_dir / name


#: Folder with the MJCF drone asset, drone configs, track files and randomization profiles: ``assets/`` of the
#: checkout (editable install), or ``quadrace/assets`` inside an installed wheel.
ASSETS_DIR = data_dir(Path(__file__).resolve().parent, "assets", "tracks")


class ConfigError(ValueError):
    """Bad user input (a file, a field or a value). The CLI prints it and exits non-zero."""


from quadrace import registration  # noqa: E402, F401  (registers the gymnasium ids; imports nothing of ours)
