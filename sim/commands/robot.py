"""``spr robot run``: the stack of ``spr run`` on the real robot or on a recorded log (DESIGN.md §7, §13).

The same :class:`robot.stack.Stack`, built from ``robot.toml`` (:mod:`robot.runner`), runs on the
``real`` backend (:class:`robot.real.RealRobot`, the drivers) or the ``replay`` backend
(:class:`robot.replay.ReplayRobot`); nothing else changes. Only robot-side modules are imported (no
MuJoCo). ``--record`` writes every frame the stack received to a log; at the end ``map.geojson`` and
``run.json`` (ticks, why it stopped, faults) are written into ``--out``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer


def register(cli) -> None:
    @cli.robot.command("run")
    def run(
        config: Path = typer.Option(..., "--config", help="robot.toml: robot, ports, stack, route, origin, start"),
        backend: str = typer.Option("real", "--backend", help="real|replay"),
        log: Optional[Path] = typer.Option(None, "--log", help="log to replay (rosbag1 .bag, rosbag2 folder / MCAP)"),
        record: Optional[Path] = typer.Option(None, "--record", help="write the frames the stack got to this log"),
        record_format: str = typer.Option("mcap", "--record-format", help="mcap|sqlite3|rosbag1"),
        out: Path = typer.Option(Path("out/robot"), "--out", help="output folder: map.geojson, run.json"),
        duration: Optional[float] = typer.Option(None, "--duration", help="[s] stop after this long (0: no limit)"),
        realtime: bool = typer.Option(False, "--realtime", help="replay at the log's rate instead of flat out"),
        quiet: bool = typer.Option(False, "--quiet", help="no progress output"),
        check: bool = typer.Option(False, "--check", help="validate the config, route and stack; open no device"),
    ) -> None:
        """Run the patrol stack on the robot (--backend real) or a log (--backend replay --log FILE)."""
        from sim.cli import fail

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
        from sim.runs.outputs import check_output_dir

        from robot.hal import HardwareFault

        check_output_dir(out)
        try:
            progress = None if quiet else (lambda t: typer.echo(f"\r t = {t:7.1f} s", nl=False, err=True))
            result = run_robot(config, backend, log, record, record_format, out, duration, realtime, progress)
        except HardwareFault as err:
            fail(str(err))
        if not quiet:
            typer.echo("", err=True)
        r = result
        typer.echo(f"spr robot run: {r['ticks']} ticks, {r['time_s']:.1f} s, stopped: {r['stopped_by']}; "
                   f"{r['spots']} spots, {r['segments']} markings, {len(r['faults'])} faults -> {out}")


def check_config(config: Path) -> str:
    """Validate ``config`` as far as possible without hardware: the file, the route, the stack."""
    from robot.runner import load_route, load_run_config
    from robot.stack import Stack

    cfg = load_run_config(config)
    route = load_route(cfg, Path(config).parent)
    Stack(cfg.robot, cfg.stack, route, (cfg.origin.lat, cfg.origin.lon), cfg.start.pose())
    r = cfg.real
    devices = [k for k in ("vesc", "steering", "lidar", "lrf", "gnss", "imu") if getattr(r, k).port]
    devices += [f"camera {c.name}" for c in r.cameras]
    return f"route of {len(route)} points; devices: {', '.join(devices) or 'none'}"


def run_robot(config: Path, backend: str, log: Path | None, record: Path | None, record_format: str,
              out: Path, duration: float | None, realtime: bool = False, progress=None) -> dict:
    """Build the backend and the stack from ``config``, run, write ``out``/map.geojson and run.json."""
    import json

    from mapping import geojson
    from mapping.geo import LocalProjection
    from robot.runner import TickReplay, load_route, load_run_config, replay_config, run_stack
    from robot.stack import Stack
    from sim.runs.outputs import atomic_write_text, output_dir
    from robot.stack import map_collection

    cfg = load_run_config(config)
    route = load_route(cfg, Path(config).parent)
    origin = (cfg.origin.lat, cfg.origin.lon)
    stack = Stack(cfg.robot, cfg.stack, route, origin, cfg.start.pose())
    if backend == "replay":
        from robot.replay import ReplayRobot

        rc = replay_config(cfg).model_copy(update={"realtime": realtime})
        robot = TickReplay(ReplayRobot(rc, log), cfg.control_dt)
    else:
        from robot.real import RealRobot

        robot = RealRobot(cfg.real, cfg.robot)
    writer = None
    if record is not None:
        from robot.logwriter import LogWriter

        writer = LogWriter(record, record_format)
    try:
        res = run_stack(robot, stack, cfg.control_dt, cfg.duration_s if duration is None else duration,
                        frame_hook=None if writer is None else writer.write_frame, progress=progress)
    finally:
        robot.close()
        if writer is not None:
            writer.close()
    snap = stack.snapshot()
    proj = LocalProjection(*origin)
    device_faults = getattr(getattr(robot, "faults", None), "entries", [])  # RealRobot's FaultLog
    faults = [list(f) for f in snap.faults] + [list(f) for f in device_faults]
    if backend == "replay":
        faults += [[0.0, "replay", w] for w in robot.inner.warnings]
    summary = {"backend": backend, "ticks": res.ticks, "time_s": res.sim_time, "stopped_by": res.stopped_by,
               "patrol_completed": bool(stack.done), "spots": len(snap.spots), "segments": len(snap.segments),
               "perception_frames": stack.perception_frames, "faults": faults,
               "timing_s": stack.timing.seconds}
    with output_dir(out) as tmp:
        atomic_write_text(tmp / "map.geojson", geojson.dumps(map_collection(snap, proj)))
        atomic_write_text(tmp / "run.json", json.dumps(summary, indent=2, default=str) + "\n")
    return summary
