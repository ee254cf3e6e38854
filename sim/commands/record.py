"""``spr record``: a sim patrol written to a ROS log, for the replay backend; the log and the files beside
it are described in :mod:`sim.runs.record`."""

from __future__ import annotations

from pathlib import Path

import typer


def check_log_options(fmt: str, compress: str, format_option: str) -> None:
    """A log's format (given as ``format_option``) and its compression, or a one-line usage error."""
    from robot.config import ConfigError
    from robot.logwriter import FORMATS, check_options
    from sim.cli import fail

    if fmt not in FORMATS:
        fail(f"{format_option}: {fmt!r} is not one of {', '.join(FORMATS)}")
    try:
        check_options(fmt, compress)
    except ConfigError as err:
        fail(f"--compress: {err}")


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
        compress: str = typer.Option(
            "none", "--compress", help="zstd (mcap, sqlite3), lz4 or bz2 (rosbag1), or none"
        ),
        quiet: bool = typer.Option(False, "--quiet", help="no progress output"),
    ) -> None:
        """Run a sim patrol and write every sensor frame the stack got to a ROS log (+ robot.toml, map)."""
        from robot.config import ConfigError
        from sim.cli import fail
        from sim.progress import Progress
        from sim.runs.record import record, sidecar
        from sim.scenario import load_scenario, resolve_path

        fmt = fmt or ("rosbag1" if out.suffix == ".bag" else "mcap")
        check_log_options(fmt, compress, "--format")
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

        with Progress("spr record: patrol", quiet=quiet) as bar:
            s = record(sc, out, fmt, progress=lambda f, t: bar.update(f, sim_time=t), compress=compress)
        typer.echo(
            f"spr record: {s['frames']} frames, {s['sim_time']:.1f} s sim in {s['wall_time']:.1f} s "
            f"-> {out} "
            f"(+ {sidecar(out, 'robot.toml').name}, {sidecar(out, 'map.geojson').name}); "
            f"{s['spots']} spots, {s['segments']} markings"
        )
