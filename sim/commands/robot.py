"""``spr robot run``: the stack of ``spr run`` on the real robot or on a recorded log (DESIGN.md §7, §13).

The same :class:`robot.stack.Stack`, built from ``robot.toml`` (:mod:`robot.runner`), runs on the
``real`` backend (:class:`robot.real.RealRobot`, the drivers) or the ``replay`` backend
(:class:`robot.replay.ReplayRobot`); nothing else changes. Only robot-side modules are imported (no
MuJoCo). ``--record`` writes every frame the stack received to a log; at the end ``map.geojson`` and
``run.json`` (ticks, why it stopped, faults) are written into ``--out``.
"""

from __future__ import annotations

from pathlib import Path

import typer


def register(cli) -> None:
    @cli.robot.command("run")
    def run(
        config: Path = typer.Option(
            ..., "--config", help="robot.toml: robot, ports, stack, route, origin, start"
        ),
        backend: str = typer.Option("real", "--backend", help="real|replay"),
        log: Path | None = typer.Option(
            None, "--log", help="log to replay (rosbag1 .bag, rosbag2 folder / MCAP)"
        ),
        record: Path | None = typer.Option(
            None, "--record", help="write the frames the stack got to this log"
        ),
        record_format: str = typer.Option("mcap", "--record-format", help="mcap|sqlite3|rosbag1"),
        out: Path = typer.Option(Path("out/robot"), "--out", help="output folder: map.geojson, run.json"),
        duration: float | None = typer.Option(
            None, "--duration", help="[s] stop after this long (0: no limit)"
        ),
        realtime: bool = typer.Option(
            False, "--realtime", help="replay at the log's rate instead of flat out"
        ),
        quiet: bool = typer.Option(False, "--quiet", help="no progress output"),
        check: bool = typer.Option(
            False, "--check", help="validate the config, route and stack; open no device"
        ),
    ) -> None:
        """Run the patrol stack on the robot (--backend real) or a log (--backend replay --log FILE)."""
        from sim.cli import fail
        from sim.runs.robot import check_config, run_robot

        if check:
            s = check_config(config)
            typer.echo(f"spr robot run: {config} is valid: {s}")
            return

        if backend not in ("real", "replay"):
            fail(f"--backend: {backend!r} is not one of real, replay")
        if backend == "replay" and log is None:
            fail("--backend replay needs --log FILE")
        if record_format not in ("mcap", "sqlite3", "rosbag1"):
            fail(f"--record-format: {record_format!r} is not one of mcap, sqlite3, rosbag1")
        from robot.hal import HardwareFault
        from sim.runs.outputs import check_output_dir

        check_output_dir(out)
        try:
            progress = None if quiet else (lambda t: typer.echo(f"\r t = {t:7.1f} s", nl=False, err=True))
            result = run_robot(config, backend, log, record, record_format, out, duration, realtime, progress)
        except HardwareFault as err:
            fail(str(err))
        if not quiet:
            typer.echo("", err=True)
        r = result
        typer.echo(
            f"spr robot run: {r['ticks']} ticks, {r['time_s']:.1f} s, stopped: {r['stopped_by']}; "
            f"{r['spots']} spots, {r['segments']} markings, {len(r['faults'])} faults -> {out}"
        )
