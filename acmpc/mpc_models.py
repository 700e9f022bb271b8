"""The MPC models in one table: a row per model, from which everything that names a model derives (the torch
dynamics' sizes, the C++ core's enum, the CLI choices and config validation of ``train --mpc-model`` and the
tracking MPC's ``--mpc-model``, the export format's checks, docs/mpc.md's table and the tests). Adding a model is
a row here, its dynamics (``acmpc.dynamics.QuadModel``: f and its Jacobians, and the same in
``acmpc/csrc/diffmpc.cpp``) and its test.

Pure Python (no torch): the CLI's ``--help`` and the export loader read it without loading the solver.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class MpcModel:
    """One MPC model. ``state`` / ``inputs``: the layout of x (nx) and u (nu) in SI units (docs/conventions.md);
    ``actor``: it can be the AC-MPC actor's model (``train --mpc-model``, exported policies); ``rates_in_state``:
    x[10:13] holds the body rates (else they are inputs); ``params``: the ``QuadParams`` fields beyond mass,
    inertia, allocation and bounds that the model uses."""

    name: str
    nx: int
    nu: int
    state: str
    inputs: str
    actor: bool
    rates_in_state: bool
    params: tuple[str, ...] = ()


# the row order is the C++ core's enum order (acmpc/csrc/diffmpc.cpp ``enum class Model``)
TABLE: tuple[MpcModel, ...] = (
    MpcModel("rotor", 13, 4, "p, q, v, omega", "four rotor thrusts (N)", actor=True, rates_in_state=True),
    MpcModel("ctbr", 10, 4, "p, q, v", "collective thrust (N), body rates (rad/s)", actor=True,
             rates_in_state=False),
    MpcModel("ctbr_loop", 13, 4, "p, q, v, omega", "collective thrust (N), body-rate commands through the world's "
             "P rate loop (rad/s)", actor=True, rates_in_state=True, params=("rate_gain",)),
    MpcModel("ctbr_lag", 17, 4, "p, q, v, omega, T (N), tau (N m)", "collective thrust command (N), body-rate "
             "commands (rad/s) through the rate loop and the motors' lag", actor=False, rates_in_state=True,
             params=("rate_gain", "motor_tau")),
)
BY_NAME: dict[str, MpcModel] = {m.name: m for m in TABLE}
MODELS: tuple[str, ...] = tuple(BY_NAME)  # every model (the tracking MPC flies all of them)
ACTOR_MODELS: tuple[str, ...] = tuple(m.name for m in TABLE if m.actor)  # the AC-MPC actor's


def model_row(name: str) -> MpcModel:
    """The table row of ``name``; an unknown name is a ConfigError naming the known ones."""
    from quadrace import ConfigError

    if name not in BY_NAME:
        raise ConfigError(f"unknown MPC model '{name}' (known: {', '.join(MODELS)})")
    return BY_NAME[name]


def state_sizes(models: tuple[str, ...] = MODELS) -> dict[int, tuple[str, ...]]:
    """nx -> the models with that state size, e.g. {13: ('rotor', 'ctbr_loop'), 10: ('ctbr',)}."""
    out: dict[int, tuple[str, ...]] = {}
    for name in models:
        out[BY_NAME[name].nx] = out.get(BY_NAME[name].nx, ()) + (name,)
    return out
