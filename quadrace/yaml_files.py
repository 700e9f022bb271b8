"""Named-or-path YAML lookup shared by drones, tracks and configs: one place for the error messages."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from quadrace import ConfigError


def resolve(name_or_path: str | Path, folder: Path, what: str) -> Path:
    """A ``.yaml``/``.yml`` path is taken as given; any other string names ``folder/<name>.yaml``."""
    path = Path(name_or_path)
    if path.suffix in (".yaml", ".yml"):
        if not path.exists():
            raise ConfigError(f"{what} file not found: {path}")
        return path
    path = folder / f"{name_or_path}.yaml"
    if not path.exists():
        known = ", ".join(sorted(p.stem for p in folder.glob("*.yaml")))
        raise ConfigError(f"unknown {what} '{name_or_path}' (built-in: {known}; or pass a .yaml path)")
    return path


def read_yaml(path: str | Path, what: str = "config") -> Any:
    path = Path(path)
    if not path.exists():
        raise ConfigError(f"{what} file not found: {path}")
    try:
        return yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: malformed YAML: {exc}") from None
