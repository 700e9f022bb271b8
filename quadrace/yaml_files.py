"""Named-or-path YAML lookup shared by drones, tracks and configs: one place for the error messages.

Files are read by ``SafeLoader`` with three changes: anchors/aliases are refused (a ~400-byte "billion laughs"
alias bomb otherwise expands for minutes), numbers like ``3e-4`` / ``1e0`` are floats as in YAML 1.2 (PyYAML's
YAML 1.1 reads them as strings), and a file over ``MAX_BYTES`` is refused before parsing; nesting deep enough to
exhaust PyYAML's recursion is a ConfigError, not a RecursionError. An integer beyond
``MAX_INT`` is refused naming its field.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import yaml

from quadrace import ConfigError

MAX_BYTES = 1_000_000  # the largest shipped file is ~3 KB; a 10,000-gate track is ~0.6 MB


class _Loader(yaml.SafeLoader):
    def compose_node(self, parent: Any, index: Any) -> Any:
        if self.check_event(yaml.AliasEvent):
            event = self.peek_event()
            raise yaml.constructor.ConstructorError(None, None, "aliases (*name) are not allowed in quadrace files",
                                                    event.start_mark)
        return super().compose_node(parent, index)


_Loader.add_implicit_resolver(  # YAML 1.2 floats: 1e0, 3e-4, -2.5E+3 (the 1.1 resolver wants a dot)
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"), list("-+0123456789"))


MAX_INT = 2**63 - 1  # no field holds more (a seed is < 2**32); beyond it a float conversion may overflow


def _field_name(path: tuple[Any, ...]) -> str:
    return "".join(f"[{k}]" if isinstance(k, int) else (f".{k}" if i else str(k)) for i, k in enumerate(path))


def check_integers(data: Any, source: str) -> Any:
    """Refuse an integer no field can hold (a 60-digit number: a typo) naming the field, before any field's own
    check converts it (where it would be an OverflowError, not a message)."""
    stack: list[tuple[tuple[Any, ...], Any]] = [((), data)]
    while stack:  # iterative: a deeply nested file is not a RecursionError here
        path, node = stack.pop()
        if isinstance(node, dict):
            stack.extend((path + (k,), v) for k, v in node.items())
        elif isinstance(node, list):
            stack.extend((path + (i,), v) for i, v in enumerate(node))
        elif isinstance(node, int) and not isinstance(node, bool) and abs(node) > MAX_INT:
            digits = len(str(abs(node)))
            raise ConfigError(f"{source}: field '{_field_name(path) or '(top level)'}' is an integer of {digits} "
                              f"digits, beyond +-{MAX_INT} (no field holds such a number), got {str(node)[:24]}...")
    return data


def loads(text: str, source: str = "<string>") -> Any:
    try:
        data = yaml.load(text, Loader=_Loader)  # noqa: S506 - _Loader is SafeLoader without aliases
    except yaml.YAMLError as exc:
        raise ConfigError(f"{source}: malformed YAML: {exc}") from None
    except RecursionError:  # PyYAML composes nested collections recursively: '[' * 1000 fits in a small file
        raise ConfigError(f"{source}: malformed YAML: nested too deeply (a quadrace file nests a few levels)") from None
    return check_integers(data, source)


def resolve(name_or_path: str | Path, folder: Path, what: str) -> Path:
    """A ``.yaml``/``.yml`` path is taken as given; any other string names ``folder/<name>.yaml``."""
    path = Path(name_or_path)
    if path.suffix in (".yaml", ".yml"):
        if not path.exists():
            # e.g. a checkout path (configs/circle_quick.yaml) typed outside the checkout, where the installed
            # package still has the file under its name
            hint = (f" (a built-in {what} of that name ships with quadrace: pass '{path.stem}')"
                    if (folder / f"{path.stem}.yaml").is_file() else "")
            raise ConfigError(f"{what} file not found: {path}{hint}")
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
    if not path.is_file():
        raise ConfigError(f"{what} file {path} is not a regular file")
    size = path.stat().st_size
    if size > MAX_BYTES:
        raise ConfigError(f"{path}: {size} bytes is more than the {MAX_BYTES} a {what} file may have")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text (byte {exc.start}: {exc.reason})") from None
    return loads(text, str(path))
