"""The stack of ``spr run`` on the real robot or on a recorded log: :func:`run_robot` builds the backend
(:class:`robot.real.RealRobot` or :class:`robot.replay.ReplayRobot`) and the :class:`robot.stack.Stack`
from ``robot.toml`` (:mod:`robot.runner`), runs it and writes ``map.geojson`` and ``run.json``. Only
robot-side modules are imported (no MuJoCo)."""

from __future__ import annotations

from pathlib import Path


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


def run_robot(
    config: Path,
    backend: str,
    log: Path | None,
    record: Path | None,
    record_format: str,
    out: Path,
    duration: float | None,
    realtime: bool = False,
    progress=None,
) -> dict:
    """Build the backend and the stack from ``config``, run, write ``out``/map.geojson and run.json."""
    import json

    from mapping import geojson
    from mapping.geo import LocalProjection
    from robot.runner import TickReplay, load_route, load_run_config, replay_config, run_stack
    from robot.stack import Stack, map_collection
    from sim.runs.outputs import atomic_write_text, output_dir

    cfg = load_run_config(config)
    route = load_route(cfg, Path(config).parent)
    origin = (cfg.origin.lat, cfg.origin.lon)
    stack = Stack(cfg.robot, cfg.stack, route, origin, cfg.start.pose())
    if backend == "replay":
        from robot.replay import ReplayRobot

        rc = replay_config(cfg).model_copy(update={"realtime": realtime})
        robot = TickReplay(ReplayRobot(rc, log), cfg.robot.control.dt)
    else:
        from robot.real import RealRobot

        robot = RealRobot(cfg.real, cfg.robot)
    writer = None
    if record is not None:
        from robot.logwriter import LogWriter

        writer = LogWriter(record, record_format)
    try:
        res = run_stack(
            robot,
            stack,
            cfg.robot.control.dt,
            cfg.duration_s if duration is None else duration,
            frame_hook=None if writer is None else writer.write_frame,
            progress=progress,
        )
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
    summary = {
        "backend": backend,
        "ticks": res.ticks,
        "time_s": res.sim_time,
        "stopped_by": res.stopped_by,
        "patrol_completed": bool(stack.done),
        "spots": len(snap.spots),
        "segments": len(snap.segments),
        "perception_frames": stack.perception_frames,
        "faults": faults,
        "timing_s": stack.timing.seconds,
    }
    with output_dir(out) as tmp:
        atomic_write_text(tmp / "map.geojson", geojson.dumps(map_collection(snap, proj)))
        atomic_write_text(tmp / "run.json", json.dumps(summary, indent=2, default=str) + "\n")
    return summary
