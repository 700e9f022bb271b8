"""The controller registry (``acmpc.controller_registry``): one entry per controller, from which the CLI's
``--controller`` choices, eval, study, bench, view and fly all read; a controller added there is flyable
everywhere without another edit."""

import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner

from acmpc import controller_registry as reg
from quadrace import ConfigError


def test_every_registered_controller_resolves_to_its_factory():
    assert reg.controller_names() == ("acmpc", "acmlp", "mpc", "l1mpc")
    assert reg.controller_names("reference") == ("mpc", "l1mpc")
    for spec in reg.CONTROLLERS.values():
        assert callable(spec.factory()), spec.entry_point
    with pytest.raises(ConfigError, match=r"unknown controller 'pd' \(known: acmpc, acmlp, mpc, l1mpc\)"):
        reg.build_controller("pd")
    with pytest.raises(ConfigError, match="needs a reference"):
        reg.build_controller("l1mpc")
    with pytest.raises(ConfigError, match="is a trained policy: give its run folder"):
        reg.build_controller("acmlp")


def test_registering_twice_or_a_bad_entry_is_refused():
    with pytest.raises(ValueError, match="registered already"):
        reg.register("mpc", "reference", "acmpc.controllers:tracking_controller", "again")
    with pytest.raises(ValueError, match="source must be one of"):
        reg.register("x", "file", "m:f", "")
    with pytest.raises(ValueError, match="'module:factory'"):
        reg.register("x", "run", "acmpc.controllers", "")
    assert "x" not in reg.CONTROLLERS


def test_the_registry_imports_no_torch():
    """The CLI reads the names at start-up: the registry must stay light."""
    code = "import sys, acmpc.controller_registry; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


class Hover:
    """A throwaway controller: the hover collective, zero rates (the contract of quadrace.controller)."""

    inputs = ("t",)
    control_dt = None

    def __init__(self, ref):
        self.ref, self.name, self.failures = ref, "hover_test", 0

    def reset(self, world, num):
        self.g = world.drone.gravity

    def act(self, states, active=None):
        return np.tile([self.g, 0.0, 0.0, 0.0], (len(states.t), 1))


def hover_factory(name, reference, settings=None, l1=None, source="reference"):
    return Hover(reference)


def test_a_registered_controller_is_a_choice_of_eval_and_flies(monkeypatch, tmp_path):
    """One register call: `quadrace eval --controller NAME` accepts and flies it, even registered after the CLI
    was imported (the choices are read from the registry when checked)."""
    from acmpc.baselines.reference import Reference
    from quadrace.drone import load_drone
    from quadrace.track import load_track
    from quadrace_cli.main import main

    monkeypatch.setattr(reg, "CONTROLLERS", dict(reg.CONTROLLERS))
    reg.register("hover_test", "reference", f"{__name__}:hover_factory", "hover thrust, no rates")
    ref = Reference.hover(load_track("hover"), load_drone("4s"), duration=1.0).save(tmp_path / "h.npz")
    r = CliRunner().invoke(main, ["eval", "--controller", "hover_test", "--reference", str(ref), "--episodes", "2",
                                  "--out", str(tmp_path / "o"), "--json"])
    assert r.exit_code == 0, r.output
    assert '"success_rate"' in r.output and (tmp_path / "o" / "eval_hover_test.json").exists()
    monkeypatch.undo()
    r = CliRunner().invoke(main, ["eval", "--controller", "hover_test", "--reference", str(ref)])
    assert r.exit_code == 2 and "'hover_test' is not one of" in r.output, r.output
