"""Options written once: ``quadrace fly``'s options are ``FlyArgs``' fields and ``quadrace train``'s are
``TrainConfig``'s, built by the one ``quadrace.command_support.dataclass_options``: every field has its flag and
help, and each click option's default is the dataclass default."""

from __future__ import annotations

import dataclasses

import click
import pytest
from click.testing import CliRunner

from acmpc.config import TrainConfig
from hil.fly_args import FlyArgs
from quadrace import ConfigError
from quadrace.command_support import dataclass_options, field_default, field_flag, option_field
from quadrace_cli.flight import fly
from quadrace_cli.main import main
from quadrace_cli.train import train

SET_BY_CODE = {"realtime_factor", "seed", "tracking"}  # FlyArgs fields with no option (command_line=False)
SHOWN_WITH_DEFAULT_ONLY = {"track", "drone"}  # fly options whose --help has no text, only the default


def _options(command: click.Command) -> dict[str, click.Option]:
    return {p.name: p for p in command.params if isinstance(p, click.Option)}


def test_every_flyargs_field_has_a_flag_and_help_and_its_option_has_the_dataclass_default():
    options, ctx = _options(fly), click.Context(fly)
    on_command_line = set()
    for f in dataclasses.fields(FlyArgs):
        assert "help" in f.metadata, f"FlyArgs.{f.name} is not declared with option_field"
        assert f.metadata["help"] or f.name in SHOWN_WITH_DEFAULT_ONLY, f"FlyArgs.{f.name} has no help"
        if not f.metadata["command_line"]:
            continue
        on_command_line.add(f.name)
        assert f.name in options, f"FlyArgs.{f.name} is in no fly_options(...) group of quadrace_cli/flight.py"
        p = options[f.name]
        assert field_flag(f) in p.opts, (f.name, p.opts)
        assert p.help == (f.metadata["help"] or None), f.name
        if f.default is dataclasses.MISSING:
            assert p.required, f.name
        else:
            assert p.get_default(ctx) == field_default(f), f.name
    assert {f.name for f in dataclasses.fields(FlyArgs)} - on_command_line == SET_BY_CODE


def test_fly_hands_its_options_to_flyargs(monkeypatch):
    import hil.fly

    got = []

    def fake_fly(args, echo):
        got.append(args)
        raise ConfigError("stop here")

    monkeypatch.setattr(hil.fly, "fly", fake_fly)
    r = CliRunner().invoke(main, ["fly", "--hil", "px4-sitl", "--state", "mocap", "--max-tilt", "30", "--dry-run",
                                  "--laps", "2", "--track", "hover"])
    assert r.exit_code == 2 and "stop here" in r.output, r.output
    args = got[0]
    assert (args.hil, args.state_source, args.max_tilt_deg, args.dry_run, args.laps, args.track) == \
        ("px4-sitl", "mocap", 30.0, True, 2, "hover")
    assert args.yes and args.policy == "builtin:gates" and args.tracking is None  # SITL: no checklist prompt
    assert args.fence_speed == FlyArgs.fence_speed and args.out == "flight"


def test_every_trainconfig_field_is_a_train_option_that_defaults_to_not_given():
    options = _options(train)
    for f in dataclasses.fields(TrainConfig):
        p = options[f.name]
        assert field_flag(f) in p.opts and p.default is None, f.name
        assert p.help.startswith(f.metadata["help"]) and p.help.endswith("]"), f.name


def test_dataclass_options_required_flag_list_and_choices():
    @dataclasses.dataclass
    class Args:
        name: str = option_field(help="required")
        sizes: list[int] = option_field([1, 2], "a list")
        fast: bool = option_field(False, "a flag")
        mode: str = option_field("a", "a choice", choices=("a", "b"))
        hidden: int = option_field(0, "set by code", command_line=False)

    @click.command()
    @dataclass_options(Args)
    def cmd(**fields):
        click.echo(repr(Args(**fields)))

    runner = CliRunner()
    assert "Missing option '--name'" in runner.invoke(cmd, []).output
    out = runner.invoke(cmd, ["--name", "x", "--sizes", "3,4", "--fast", "--mode", "b"]).output
    assert "name='x', sizes=[3, 4], fast=True, mode='b', hidden=0" in out, out
    assert "Invalid value for '--mode'" in runner.invoke(cmd, ["--name", "x", "--mode", "c"]).output
    assert Args(name="y").sizes is not Args(name="z").sizes  # a list default is copied


@pytest.mark.parametrize("hidden", [True, False])
def test_a_field_without_a_click_type_is_refused_at_build_time(hidden):
    @dataclasses.dataclass
    class Args:
        thing: object = option_field(None, "no click type", command_line=not hidden)

    if hidden:
        dataclass_options(Args)(lambda **kw: None)  # not an option: nothing to type
    else:
        with pytest.raises(TypeError, match="--thing"):
            dataclass_options(Args)(lambda **kw: None)
