"""Options written once: ``quadrace fly``'s options are ``FlyArgs``' fields, ``quadrace eval``'s ``EvalArgs``'
and ``quadrace train``'s ``TrainConfig``'s, built by the one ``quadrace.command_support.dataclass_options``: every
field has its flag and help, and each click option's default is the dataclass default."""

from __future__ import annotations

import dataclasses

import click
import pytest
from click.testing import CliRunner

from acmpc.config import TrainConfig
from acmpc.eval_args import EvalArgs
from hil.fly_args import FlyArgs
from quadrace import ConfigError
from quadrace.command_support import dataclass_options, field_default, field_flag, option_field
from quadrace_cli.evaluate import eval_cmd
from quadrace_cli.flight import fly
from quadrace_cli.main import main
from quadrace_cli.train import train

# fields with no option (command_line=False), and options whose --help has no text, only the default
ARGS = {"fly": (FlyArgs, fly, {"realtime_factor", "seed", "tracking"}, {"track", "drone"}),
        "eval": (EvalArgs, eval_cmd, {"run", "tracking"}, set())}


def _options(command: click.Command) -> dict[str, click.Option]:
    return {p.name: p for p in command.params if isinstance(p, click.Option)}


@pytest.mark.parametrize("command", ARGS)
def test_every_args_field_has_a_flag_and_help_and_its_option_has_the_dataclass_default(command):
    cls, cmd, set_by_code, default_only = ARGS[command]
    options, ctx = _options(cmd), click.Context(cmd)
    on_command_line = set()
    for f in dataclasses.fields(cls):
        assert "help" in f.metadata, f"{cls.__name__}.{f.name} is not declared with option_field"
        assert f.metadata["help"] or f.name in default_only, f"{cls.__name__}.{f.name} has no help"
        if not f.metadata["command_line"]:
            continue
        on_command_line.add(f.name)
        assert f.name in options, f"{cls.__name__}.{f.name} is in no option group of the {command} command"
        p = options[f.name]
        assert field_flag(f) in p.opts, (f.name, p.opts)
        assert p.help == (f.metadata["help"] or None), f.name
        if f.default is dataclasses.MISSING:
            assert p.required, f.name
        else:
            assert p.get_default(ctx) == field_default(f), f.name
    assert {f.name for f in dataclasses.fields(cls)} - on_command_line == set_by_code
    assert set(options) - on_command_line <= _own_options(command)


def _own_options(command: str) -> set[str]:
    """The options a command writes itself (not fields of its dataclass)."""
    tracking = {"mpc_lead", "mpc_model", "mpc_thrust_fraction", "mpc_clock", "mpc_coast"}
    return tracking | ({"controller", "reference", "restore"} if command == "fly" else set())


@pytest.mark.parametrize("argv, message", [
    (["--sb3-normalize", "v.pkl", "run"], "--sb3-normalize is for --sb3"),
    (["--policy", "p.qpol", "--controller", "mpc"], "--policy flies an export: drop"),
    (["--controller", "mpc", "--reference", "r.npz", "--video", "v.mp4"], "--video and --matrix work on a run"),
    (["--controller", "mpc", "--reference", "r.npz", "runs/x"], "flies a reference, not a run: drop 'runs/x'"),
    (["--reference", "r.npz"], "--reference needs --controller mpc|l1mpc"),
    ([], "give a run folder, or --controller mpc|l1mpc --reference ref.npz"),
    (["runs/x", "--mpc-model", "ctbr"], "are for --controller mpc|l1mpc, not a run"),
    (["--controller", "mpc", "--reference", "r.npz", "--l1-unmatched-ff"],
     "--l1-unmatched-ff is for --controller l1mpc, not mpc"),
    (["runs/x", "--matrix", "--track", "circle"], "--matrix chooses the models itself"),
    (["runs/x", "--nproc", "2", "--video", "v.mp4"], "--nproc flies the chunked evaluation"),
])
def test_eval_refuses_option_combinations_it_would_ignore(argv, message):
    """``EvalArgs.validate``, before anything is loaded: exit 2 and the reason."""
    r = CliRunner().invoke(main, ["eval", *argv])
    assert r.exit_code == 2 and message in r.output, r.output


def test_eval_reads_a_zip_run_argument_as_an_sb3_model():
    args = EvalArgs(run="model.zip")
    assert (args.sb3, args.run, args.chunked) == ("model.zip", None, True)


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
