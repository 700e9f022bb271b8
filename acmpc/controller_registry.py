"""The names of the controllers eval, study, bench, view and fly can fly, and where each is built: one entry each.

Light to import (no torch): the CLI reads the names for its ``--controller`` choices at start-up, and the module
that builds a controller is imported only when one is built (``entry_point`` "module:factory", as gymnasium's
registry). Adding a controller: its module (a class with the ``quadrace.controller.Controller`` contract and a
factory), one ``register`` line below, and its test.

A factory's signature depends on the controller's ``source``:
- ``"run"`` (a trained policy): ``factory(name, run) -> (controller, TrainConfig)``, ``run`` a run folder;
- ``"reference"`` (a model-based baseline): ``factory(name, reference, settings=None, l1=None, source=...) ->
  controller``, ``reference`` a ``acmpc.baselines.reference.Reference``, ``settings`` its ``TrackingSettings``,
  ``l1`` the ``L1Settings`` of a controller that has an L1 element, ``source`` the reference's name in its
  refusals (its file); the controller keeps the reference as ``.ref``.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any

import click

from quadrace import ConfigError

SOURCES = ("run", "reference")


@dataclass(frozen=True)
class ControllerSpec:
    name: str
    source: str  # one of SOURCES: what the controller is built from
    entry_point: str  # "module:factory"
    help: str  # one line for the CLI's help

    def factory(self):
        """The factory callable, imported now."""
        module, _, attr = self.entry_point.partition(":")
        return getattr(importlib.import_module(module), attr)


CONTROLLERS: dict[str, ControllerSpec] = {}


def register(name: str, source: str, entry_point: str, help: str) -> None:
    """Add a controller; a name is registered once."""
    if name in CONTROLLERS:
        raise ValueError(f"controller '{name}' is registered already")
    if source not in SOURCES:
        raise ValueError(f"controller '{name}': source must be one of {SOURCES}, got {source!r}")
    if ":" not in entry_point:
        raise ValueError(f"controller '{name}': entry_point must be 'module:factory', got {entry_point!r}")
    CONTROLLERS[name] = ControllerSpec(name, source, entry_point, help)


def controller_names(source: str | None = None) -> tuple[str, ...]:
    """The registered names (only those built from ``source`` when given), in registration order."""
    return tuple(n for n, s in CONTROLLERS.items() if source is None or s.source == source)


def controller_spec(name: str) -> ControllerSpec:
    """The entry of ``name``; an unknown name is a ConfigError listing the known ones."""
    if name not in CONTROLLERS:
        raise ConfigError(f"unknown controller '{name}' (known: {', '.join(CONTROLLERS)})")
    return CONTROLLERS[name]


class ControllerChoice(click.Choice):
    """A ``--controller`` option's type: the registered names (of ``source``), read when a value is checked, so a
    controller registered after the CLI was imported is a choice too."""

    def __init__(self, source: str | None = None):
        self.source = source
        super().__init__(controller_names(source))

    @property
    def choices(self) -> tuple[str, ...]:
        return controller_names(self.source)

    @choices.setter
    def choices(self, value) -> None:  # click.Choice.__init__ sets it; the registry is the truth
        pass


def controller_help(source: str | None = None) -> str:
    """'name: help; ...' for the CLI's ``--controller`` help."""
    return "; ".join(f"{n}: {CONTROLLERS[n].help}" for n in controller_names(source))


def build_controller(name: str, *, run=None, reference: Any = None, settings=None, l1=None):
    """Build ``name`` from a run folder (source "run") or a reference (source "reference": a ``Reference`` or the
    path of one). Returns (controller, TrainConfig or None)."""
    spec = controller_spec(name)
    if spec.source == "reference":
        if reference is None:
            raise ConfigError(f"controller '{name}' needs a reference: --reference ref.npz (quadrace plan TRACK)")
        from acmpc.baselines.reference import Reference

        if isinstance(reference, Reference):
            ref, source = reference, "reference"
        else:
            ref, source = Reference.load(reference), str(reference)
        return spec.factory()(name, ref, settings=settings, l1=l1, source=source), None
    if run is None:
        raise ConfigError(f"controller '{name}' is a trained policy: give its run folder")
    return spec.factory()(name, run)


register("acmpc", "run", "acmpc.controllers:policy_controller", "a trained AC-MPC run (the policy mean)")
register("acmlp", "run", "acmpc.controllers:policy_controller", "a trained AC-MLP run (the policy mean)")
register("mpc", "reference", "acmpc.controllers:tracking_controller", "tracking MPC on --reference")
register("l1mpc", "reference", "acmpc.controllers:tracking_controller",
         "tracking MPC + L1 adaptive collective thrust on --reference")
