"""Shipped policies: exported policy files in ``assets/policies/`` (``NAME.qpol``, written by ``quadrace export``,
and ``NAME.json``: the run it came from, what it was trained on and its evaluation), flown by name:
``quadrace fly --policy NAME``. A name that is not shipped is refused with the list of those that are."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from quadrace import ASSETS_DIR, ConfigError

POLICY_DIR = ASSETS_DIR / "policies"


def shipped() -> dict[str, Path]:
    """{name: policy file} of every shipped policy."""
    return {p.stem: p for p in sorted(POLICY_DIR.glob("*.qpol"))}


def card(name: str) -> dict[str, Any]:
    """The shipped policy's ``NAME.json`` (training and evaluation record)."""
    path = POLICY_DIR / f"{name}.json"
    if not path.exists():
        raise ConfigError(f"shipped policy '{name}' has no {path.name}")
    return json.loads(path.read_text())


def policy_track(spec: str) -> str:
    """The track a policy (shipped name or ``.qpol``) was trained on: its card's, else its manifest's."""
    name = Path(spec).stem
    if (POLICY_DIR / f"{name}.json").exists():
        return card(name)["track"]
    from hil.export import load_policy

    return load_policy(resolve(spec)).manifest["track"]["name"]


def resolve(spec: str) -> str:
    """A --policy value -> what ``PolicyRunner`` loads: builtin/reference specs and existing files as they are,
    a shipped name -> its file; a bare name that is not shipped -> ConfigError listing the shipped ones."""
    if spec.startswith(("builtin:", "reference:")) or Path(spec).exists():
        return spec
    names = shipped()
    if spec in names:
        return str(names[spec])
    if "/" not in spec and "." not in spec:
        listed = ", ".join(names) if names else "none"
        raise ConfigError(f"--policy {spec!r}: no such file and no shipped policy of that name (shipped: {listed}; "
                          f"{POLICY_DIR}); or builtin:gates / builtin:hover / an export file")
    return spec  # a file path that does not exist: the loader says so
