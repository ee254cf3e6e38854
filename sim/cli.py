"""The ``spr`` console script: one subcommand per user job.

Each job lives in its own module under ``sim/commands/`` with a ``register(cli)`` function that adds its
commands to the groups below; heavy imports happen inside the command bodies, so ``spr --help`` is quick
and the robot-side commands do not pull in the simulator.
"""

from __future__ import annotations

import errno
import importlib
import math
import os
import signal
import sys
import threading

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
calibrate_app = typer.Typer(help="Fit the twin's models to a robot's logs.", no_args_is_help=True)
faults_app = typer.Typer(help="Inject faults and see what the robot makes of them.", no_args_is_help=True)
app.add_typer(bench_app, name="bench")
app.add_typer(eval_app, name="eval")
app.add_typer(train_app, name="train")
app.add_typer(robot_app, name="robot")
app.add_typer(calibrate_app, name="calibrate")
app.add_typer(faults_app, name="faults")

# Command modules, in the order their jobs appear in `spr --help`.
COMMAND_MODULES = [
    "sim.commands.run",
    "sim.commands.world",
    "sim.commands.drive",
    "sim.commands.tune",
    "sim.commands.teleop",
    "sim.commands.bench_sim",
    "sim.commands.eval_perception",
    "sim.commands.eval_images",
    "sim.commands.eval_localisation",
    "sim.commands.bench_perception",
    "sim.commands.bench_run",
    "sim.commands.dataset",
    "sim.commands.train",
    "sim.commands.sweep",
    "sim.commands.record",
    "sim.commands.robot",
    "sim.commands.calibrate",
    "sim.commands.patrol",
    "sim.commands.faults",
]


class Groups:
    """What a command module's ``register`` receives."""

    app = app
    bench = bench_app
    eval = eval_app
    train = train_app
    robot = robot_app
    calibrate = calibrate_app
    faults = faults_app


for _name in COMMAND_MODULES:
    importlib.import_module(_name).register(Groups)


def fail(message: str, code: int = 2) -> None:
    """Print a one-line error to stderr and exit non-zero."""
    typer.echo(f"spr: error: {message}", err=True)
    raise typer.Exit(code)


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread like Ctrl-C: whatever a command does on an interrupt (stop the
    robot, keep a sweep's rows, leave the previous outputs) it does on a kill too."""


def _terminate(signum, frame) -> None:
    raise Terminated


def _finite(ctx, param, value):
    """Every option and argument: a float given on the command line is finite (``--speed nan`` is not a
    speed)."""
    values = value if isinstance(value, (list, tuple)) else [value]
    for v in values:
        if isinstance(v, float) and not math.isfinite(v):
            raise typer.BadParameter(f"{v} is not a finite number", ctx=ctx, param=param)
    return value


def _check_floats(command) -> None:
    """Chain :func:`_finite` before every parameter's own callback, in every command."""
    for param in command.params:
        own = param.callback

        def check(ctx, p, value, own=own):
            value = _finite(ctx, p, value)
            return own(ctx, p, value) if own is not None else value

        param.callback = check
    for sub in getattr(command, "commands", {}).values():
        _check_floats(sub)


def _given(args: list[str], param) -> str | None:
    """The text given for ``param`` on the command line (``--opt VALUE`` or ``--opt=VALUE``), if any."""
    for opt in getattr(param, "opts", ()):
        for i, a in enumerate(args):
            if a == opt and i + 1 < len(args):
                return args[i + 1]
            if a.startswith(opt + "="):
                return a[len(opt) + 1 :]
    return None


def usage_line(err, args: list[str]) -> str:
    """A usage error (unknown option, bad value, missing argument) as one line: the command, what is
    wrong, and the value given."""
    from typer._click.exceptions import BadParameter, MissingParameter

    where = err.ctx.command_path if err.ctx is not None else "spr"
    text = " ".join(err.format_message().split())
    if isinstance(err, BadParameter) and not isinstance(err, MissingParameter) and err.param is not None:
        given = _given(args, err.param)
        if given is not None and repr(given) not in text and given not in text:
            text += f" (got {given!r})"
    return f"spr: error: {where}: {text} (see {where} --help)"


def run_cli(args: list[str] | None = None) -> int:
    """Run the command line on ``args`` (default ``sys.argv[1:]``) and return the exit status. Every error
    is one line on stderr: a bad option or argument, a bad file (:class:`robot.config.ConfigError`),
    a file system error; Ctrl-C (and SIGTERM) prints ``spr: interrupted`` and gives 130."""
    from typer._click.exceptions import NoArgsIsHelpError, UsageError

    from robot.config import ConfigError
    from sim.runs.outputs import RunFailed

    args = list(sys.argv[1:] if args is None else args)
    command = typer.main.get_command(app)
    _check_floats(command)
    try:
        with command.make_context("spr", args) as ctx:
            command.invoke(ctx)
        return 0
    except typer.Exit as e:
        return e.exit_code
    except NoArgsIsHelpError as e:
        typer.echo(e.ctx.get_help())
        return 2
    except UsageError as e:
        typer.echo(usage_line(e, args), err=True)
        return 2
    except ConfigError as err:
        typer.echo(f"spr: error: {err}", err=True)
        return 2
    except RunFailed as err:
        typer.echo(f"spr: error: {err}", err=True)
        return 1
    except (KeyboardInterrupt, typer.Abort) as e:
        typer.echo("spr: terminated" if isinstance(e, Terminated) else "spr: interrupted", err=True)
        return 143 if isinstance(e, Terminated) else 130
    except OSError as err:
        if err.errno == errno.EPIPE:  # the reader went away (spr ... | head)
            return 1
        where = f": {err.filename}" if err.filename else ""
        typer.echo(f"spr: error{where}: {err.strerror or err}", err=True)
        return 1


def main() -> None:
    from sim.streams import configure_cli_logging

    configure_cli_logging()
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _terminate)
    sys.exit(run_cli())


if __name__ == "__main__":
    main()
