"""The MPC model table (acmpc.mpc_models) is the one source of every place that names a model: the torch
dynamics, the C++ core's enum, the CLI choices and config validation, the export checks and docs/mpc.md."""

import pytest

from acmpc.mpc_models import ACTOR_MODELS, MODELS, TABLE, model_row, state_sizes
from quadrace import ConfigError

DOCS = __import__("pathlib").Path(__file__).resolve().parents[1] / "docs" / "mpc.md"


@pytest.mark.parametrize("row", TABLE, ids=lambda r: r.name)
def test_each_row_is_the_model_the_dynamics_and_the_core_build(row):
    from acmpc import _native
    from acmpc.dynamics import QuadParams, make_model, rate_is_state
    from quadrace.drone import load_drone

    model = make_model(row.name, load_drone("4s"))
    assert (model.nx, model.nu) == (row.nx, row.nu)
    assert _native.model_sizes(row.name) == (row.nx, row.nu)  # the C++ table agrees
    assert int(_native.model_enum(row.name)) == TABLE.index(row)  # enum order = row order
    assert rate_is_state(row.name) == row.rates_in_state
    for name in row.params:
        assert hasattr(QuadParams, name) or name in QuadParams.__dataclass_fields__
    assert f"`{row.name}`" in DOCS.read_text()


def test_the_choices_and_checks_derive_from_the_table():
    from click import Choice

    from acmpc.config import MPC_MODELS, TrainConfig
    from quadrace_cli.evaluate import tracking_mpc_options

    assert MPC_MODELS == ACTOR_MODELS == tuple(r.name for r in TABLE if r.actor)
    assert "ctbr_lag" in MODELS and "ctbr_lag" not in ACTOR_MODELS  # the tracking MPC's only
    opts = {p.name: p for p in tracking_mpc_options(lambda **kw: None).__click_params__}
    assert isinstance(opts["mpc_model"].type, Choice) and tuple(opts["mpc_model"].type.choices) == MODELS
    with pytest.raises(ConfigError, match="mpc_model"):
        TrainConfig(mpc_model="ctbr_lag").validate()
    assert state_sizes(ACTOR_MODELS) == {13: ("rotor", "ctbr_loop"), 10: ("ctbr",)}
    with pytest.raises(ConfigError, match="unknown MPC model 'nope' \\(known: rotor, ctbr, ctbr_loop, ctbr_lag\\)"):
        model_row("nope")
