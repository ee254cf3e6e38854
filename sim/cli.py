"""The ``spr`` console script: one subcommand per user job.

Each job lives in its own module under ``sim/commands/`` with a ``register(cli)`` function that adds its
commands to the groups below; heavy imports happen inside the command bodies, so ``spr --help`` is quick
and the robot-side commands do not pull in the simulator.
"""

from __future__ import annotations

import importlib
import os
import sys

import typer

# MuJoCo renders headless on the CPU unless the user chose otherwise (no GPU needed).
os.environ.setdefault("MUJOCO_GL", "egl")

app = typer.Typer(
    name="spr",
    help="spr-twin: a digital twin of the Security Patrol Robot that patrols and maps parking lots.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
bench_app = typer.Typer(
    help="Benchmarks: print a table, or one JSON object with --json.", no_args_is_help=True
)
eval_app = typer.Typer(help="Evaluate a stage against ground truth.", no_args_is_help=True)
train_app = typer.Typer(help="Train models in the twin (extra 'train').", no_args_is_help=True)
robot_app = typer.Typer(help="Run the stack on the real robot or on a recorded log.", no_args_is_help=True)
app.add_typer(bench_app, name="bench")
app.add_typer(eval_app, name="eval")
app.add_typer(train_app, name="train")
app.add_typer(robot_app, name="robot")

# Command modules, in the order their jobs appear in `spr --help`.
COMMAND_MODULES = [
    "sim.commands.run",
    "sim.commands.world",
    "sim.commands.drive",
    "sim.commands.tune",
    "sim.commands.teleop",
    "sim.commands.bench_sim",
    "sim.commands.eval_perception",
    "sim.commands.bench_perception",
    "sim.commands.bench_run",
    "sim.commands.dataset",
    "sim.commands.train",
    "sim.commands.sweep",
    "sim.commands.record",
    "sim.commands.robot",
    "sim.commands.patrol",
]


class Groups:
    """What a command module's ``register`` receives."""

    app = app
    bench = bench_app
    eval = eval_app
    train = train_app
    robot = robot_app


for _name in COMMAND_MODULES:
    importlib.import_module(_name).register(Groups)


def fail(message: str, code: int = 2) -> None:
    """Print a one-line error to stderr and exit non-zero."""
    typer.echo(f"spr: error: {message}", err=True)
    raise typer.Exit(code)


def main() -> None:
    from robot.config import ConfigError
    from sim.streams import configure_cli_logging

    configure_cli_logging()
    try:
        app()
    except ConfigError as err:
        typer.echo(f"spr: error: {err}", err=True)
        sys.exit(2)
    except KeyboardInterrupt:
        typer.echo("spr: interrupted", err=True)
        sys.exit(130)


if __name__ == "__main__":
    main()
