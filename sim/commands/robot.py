"""``spr robot run`` and ``spr robot patrol``: the stack of ``spr run`` on the real robot or on logs.

``spr robot run``: the same :class:`robot.stack.Stack`, built from ``robot.toml`` (:mod:`robot.runner`),
runs on the ``real`` backend (:class:`robot.real.RealRobot`, the drivers) or the ``replay`` backend
(:class:`robot.replay.ReplayRobot`); nothing else changes. ``--record`` writes every frame the stack
received to a log; at the end ``map.geojson``, ``run.json`` (ticks, why it stopped, faults, the final
pose and what the estimator fused and rejected), ``localisation.md`` and the trajectories
``trajectory.tum`` and ``trajectory_ekf.tum`` (TUM format, for evo) are written into ``--out``. A log is
replayed to its end; a route is optional there (the real robot needs one).

``spr robot patrol``: the logs of repeated patrols of one lot, each replayed through that stack, then
the multi-patrol inspection: ``occupancy.csv``, ``violations.csv``, ``map.geojson`` with each spot's
``history``, ``occupancy.png``, ``report.md`` and ``summary.json`` (:func:`sim.runs.robot.run_patrol_logs`).

Only robot-side modules are imported (no MuJoCo).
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
        compress: str = typer.Option(
            "none", "--compress", help="--record's compression: zstd (mcap, sqlite3), lz4 or bz2 (rosbag1)"
        ),
        out: Path = typer.Option(
            Path("out/robot"), "--out", help="output folder: map, run.json, localisation.md, trajectories"
        ),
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
        force: bool = typer.Option(
            False, "--force", help="replace --out even if it holds something else than an earlier output"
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
        from sim.commands.record import check_log_options

        check_log_options(record_format, compress, "--record-format")
        from robot.hal import HardwareFault
        from sim.progress import Progress
        from sim.runs.outputs import check_output_dir

        check_output_dir(out, "robot run", force)
        try:
            with Progress(f"spr robot run ({backend}):", None, time_label="t", quiet=quiet) as bar:
                result = run_robot(
                    config,
                    backend,
                    log,
                    record,
                    record_format,
                    out,
                    duration,
                    realtime,
                    lambda t, length: bar.update(t, sim_time=t, total=length),
                    compress=compress,
                    force=force,
                )
        except HardwareFault as err:
            fail(str(err))
        r = result
        typer.echo(
            f"spr robot run: {r['ticks']} ticks, {r['time_s']:.1f} s, stopped: {r['stopped_by']}; "
            f"{r['spots']} spots, {r['segments']} markings, {len(r['faults'])} faults -> {out}"
        )
        loc, p = r["localisation"], r["localisation"]["final_pose"]
        if p is not None:
            ekf = loc["ekf"]
            gnss = (
                f"GNSS {ekf.get('gnss fused', 0)} fused, {ekf.get('gnss rejected', 0)} rejected, "
                f"{ekf.get('gnss re-acquired', 0)} re-acquired"
            )
            typer.echo(
                f"  final pose x {p['x']:.2f} m, y {p['y']:.2f} m, yaw {p['yaw_deg']:.1f}° "
                f"(lat {p['lat']:.7f}, lon {p['lon']:.7f}); {gnss} (localisation.md)"
            )

    @cli.robot.command("patrol")
    def patrol(
        config: Path = typer.Option(..., "--config", help="robot.toml: robot, stack, route, origin, start"),
        logs: list[Path] = typer.Option(
            ..., "--log", help="one patrol's log (rosbag1 .bag, rosbag2 folder / MCAP); repeat, in order"
        ),
        out: Path = typer.Option(Path("out/robot-patrol"), "--out", help="output folder"),
        times: list[str] | None = typer.Option(
            None, "--time", help="HH:MM of each patrol, one per --log (default: each log's first time stamp)"
        ),
        long_term_patrols: int | None = typer.Option(
            None, "--long-term-patrols", help="long-term parking: a vehicle seen this many patrols in a row"
        ),
        long_term_h: float | None = typer.Option(
            None, "--long-term-h", help="long-term parking also: parked longer than this many hours"
        ),
        same_vehicle_m: float | None = typer.Option(
            None,
            "--same-vehicle-m",
            help="metres of mean nearest-point distance below which two views are the same vehicle",
        ),
        quiet: bool = typer.Option(False, "--quiet", help="no progress output"),
        force: bool = typer.Option(
            False, "--force", help="replace --out even if it holds something else than an earlier output"
        ),
    ) -> None:
        """Replay the logs of repeated patrols of one lot and write the per-spot history (empty / occupied /
        continuing), long-term parking and a report, as spr patrol does in the twin."""
        from sim.progress import Progress
        from sim.runs.robot import run_patrol_logs

        with Progress("spr robot patrol:", len(logs), unit="logs", quiet=quiet) as bar:
            res = run_patrol_logs(
                config,
                logs,
                out,
                times or None,
                long_term_patrols,
                long_term_h,
                same_vehicle_m,
                progress=lambda k, t: bar.update(k, note=f"log {k + 1}: t {t:.1f} s"),
                force=force,
            )
        per = res.summary["inspection"]["per_patrol"]
        occupied = "/".join(str(p["occupied"] + p["continuing"]) for p in per)
        typer.echo(
            f"spr robot patrol: {len(logs)} patrols, {len(res.inspection.ref_polygons)} spots, "
            f"occupied per patrol {occupied}, {len(res.inspection.violations)} long-term -> {out}"
        )
