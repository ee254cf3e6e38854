"""``spr record``: a sim patrol written to a ROS log, for the replay backend.

The patrol runs exactly as in ``spr run`` (:func:`sim.runs.patrol.simulate`); every
:class:`SensorFrame` the stack received is written with :class:`robot.logwriter.LogWriter`. Beside the log go

* ``<log>.robot.toml`` — a ``robot.toml`` (:mod:`robot.runner`) with the scenario's robot and stack
  config, origin, route and start pose, so that
  ``spr robot run --config <log>.robot.toml --backend replay --log <log>`` replays the run through the
  same stack;
* ``<log>.map.geojson`` — the map the sim run produced, to compare the replayed map with.

(``<log>`` without a ``.bag`` suffix.) Commands the stack sends on replay go nowhere: the log sets the
motion, so with deterministic perception and mapping the replayed map equals the recorded one.
"""

from __future__ import annotations

from pathlib import Path

import typer


def register(cli) -> None:
    @cli.app.command("record")
    def record_cmd(
        scenario: str | None = typer.Argument(
            None, help="scenario TOML (or a name in scenarios/); default: built in"
        ),
        out: Path = typer.Option(
            ..., "--out", help="log to write: a rosbag2 folder (mcap/sqlite3) or a .bag file"
        ),
        fmt: str | None = typer.Option(
            None, "--format", help="mcap|sqlite3|rosbag1 (default: rosbag1 for .bag, else mcap)"
        ),
        seed: int | None = typer.Option(None, "--seed", help="override the scenario seed"),
        duration: float | None = typer.Option(
            None, "--duration", help="[s] override the scenario's sim time limit"
        ),
        quiet: bool = typer.Option(False, "--quiet", help="no progress output"),
    ) -> None:
        """Run a sim patrol and write every sensor frame the stack got to a ROS log (+ robot.toml, map)."""
        from robot.config import ConfigError
        from sim.cli import fail
        from sim.runs.record import record, sidecar
        from sim.scenario import load_scenario, resolve_path

        fmt = fmt or ("rosbag1" if out.suffix == ".bag" else "mcap")
        if fmt not in ("mcap", "sqlite3", "rosbag1"):
            fail(f"--format: {fmt!r} is not one of mcap, sqlite3, rosbag1")
        if out.exists() and not out.is_dir() and fmt != "rosbag1":
            fail(f"--out {out}: exists and is not a folder (a rosbag2 log is a folder)")
        path = resolve_path(scenario) if scenario else None
        if path is not None and not path.is_file():
            raise ConfigError(f"{path}: no such scenario file")
        overrides: dict = {}
        if seed is not None:
            overrides["seed"] = seed
        if duration is not None:
            overrides["duration_s"] = duration
        sc = load_scenario(path, overrides)

        def prog(f, t):
            typer.echo(f"\r patrol {100 * f:5.1f} %  sim {t:6.1f} s", nl=False, err=True)

        s = record(sc, out, fmt, progress=None if quiet else prog)
        if not quiet:
            typer.echo("", err=True)
        typer.echo(
            f"spr record: {s['frames']} frames, {s['sim_time']:.1f} s sim in {s['wall_time']:.1f} s "
            f"-> {out} "
            f"(+ {sidecar(out, 'robot.toml').name}, {sidecar(out, 'map.geojson').name}); "
            f"{s['spots']} spots, {s['segments']} markings"
        )
