"""quadrace command line: the root group and where each command lives.

The commands (parse, call library functions, print) live in this package, on top of the layers (world
``quadrace`` -> learning ``acmpc`` -> flight ``hil``): ``world.py`` (track, bench env, aero), ``train.py``,
``evaluate.py`` (eval, replay, view), ``studies.py`` (study, plan), ``bench.py`` (solver and training benchmarks),
``flight.py`` (export, fly, fly-check, bench policy). Every command turns a ``quadrace.ConfigError`` (bad
file/field/value) into a clear message and exit code 2 (``quadrace.command_support.friendly_errors``). The
console script ``quadrace`` and ``python -m quadrace`` (``quadrace/__main__.py``) both run ``main``.
"""

from __future__ import annotations

import click

from quadrace_cli.bench import bench_mpc, bench_mpc_accuracy, bench_tracking, bench_train
from quadrace_cli.evaluate import eval_cmd, replay, view
from quadrace_cli.flight import bench_policy_cmd, export_cmd, fly, fly_check_cmd
from quadrace_cli.studies import plan, study
from quadrace_cli.train import checkpoint, train
from quadrace_cli.world import aero, bench_env, track


@click.group()
@click.version_option(package_name="quadrace")
def main() -> None:
    """quadrace: train agile quadrotor racing policies with AC-MPC in MuJoCo and fly them on PX4."""


@main.group()
def bench() -> None:
    """Benchmarks of the hot paths (print numbers; --json for machines)."""


for name, command in {"env": bench_env, "mpc": bench_mpc, "mpc-accuracy": bench_mpc_accuracy,
                      "tracking": bench_tracking, "train": bench_train, "policy": bench_policy_cmd}.items():
    bench.add_command(command, name)
for command in (train, eval_cmd, replay, plan, study, checkpoint, track, view, export_cmd, fly, fly_check_cmd, aero):
    main.add_command(command)
