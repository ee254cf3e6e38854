"""``spr record``: a sim patrol written to a ROS log, for the replay backend (DESIGN.md §7).

The patrol runs exactly as in ``spr run`` (:func:`sim.runs.patrol.simulate`); every :class:`SensorFrame` the stack
received is written with :class:`robot.logwriter.LogWriter`. Beside the log go

* ``<log>.robot.toml`` — a ``robot.toml`` (:mod:`robot.runner`) with the scenario's robot and stack
  config, origin, route and start pose, so that
  ``spr robot run --config <log>.robot.toml --backend replay --log <log>`` replays the run through the
  same stack;
* ``<log>.map.geojson`` — the map the sim run produced, to compare the replayed map with.

(``<log>`` without a ``.bag`` suffix.) Commands the stack sends on replay go nowhere: the log sets the
motion, so with deterministic perception and mapping the replayed map equals the recorded one."""

from __future__ import annotations

import math
from pathlib import Path


def sidecar(log: Path, what: str) -> Path:
    """``<log>.<what>`` with a ``.bag`` suffix dropped (``run.bag`` -> ``run.robot.toml``)."""
    base = log.with_suffix("") if log.suffix == ".bag" else log
    return base.with_name(f"{base.name}.{what}")


def run_config_text(sc, lot) -> str:
    """The ``robot.toml`` that replays a recording of scenario ``sc`` on ``lot``."""
    from robot.config import dump_toml
    from robot.runner import RobotRunConfig, RouteConfig, StartPose

    cfg = RobotRunConfig(
        name=sc.name,
        robot=sc.robot,
        stack=sc.stack,
        origin=sc.origin,
        route=RouteConfig(waypoints=tuple((float(x), float(y)) for x, y in lot.route)),
        start=StartPose(x=lot.start.x, y=lot.start.y, yaw_deg=math.degrees(lot.start.yaw)),
    )
    head = (
        f"# written by spr record from scenario {sc.name!r} (seed {sc.seed}); replay with\n"
        f"# spr robot run --config THIS --backend replay --log LOG\n"
    )
    return head + dump_toml(cfg)


def record(sc, log: Path, fmt: str = "mcap", progress=None) -> dict:
    """Simulate ``sc``, write the log and its two sidecars; returns a small summary."""
    from mapping import geojson
    from mapping.geo import LocalProjection
    from robot.logwriter import LogWriter
    from robot.stack import map_collection
    from sim.runs.outputs import atomic_write_text
    from sim.runs.patrol import simulate

    log = Path(log)
    log.parent.mkdir(parents=True, exist_ok=True)
    writer = LogWriter(log, fmt)
    frames = 0

    def hook(frame) -> None:
        nonlocal frames
        writer.write_frame(frame)
        frames += 1

    try:
        result = simulate(sc, progress=progress, frame_hook=hook)
    except BaseException:
        import shutil

        writer._writer.close()  # no half-written log: drop the temporary file
        if writer._tmp.is_dir():
            shutil.rmtree(writer._tmp, ignore_errors=True)
        else:
            writer._tmp.unlink(missing_ok=True)
        raise
    writer.close()
    proj = LocalProjection(sc.origin.lat, sc.origin.lon)
    atomic_write_text(sidecar(log, "robot.toml"), run_config_text(sc, result.lot))
    atomic_write_text(sidecar(log, "map.geojson"), geojson.dumps(map_collection(result.snapshot, proj)))
    return {
        "frames": frames,
        "sim_time": result.sim_time,
        "wall_time": result.wall_time,
        "spots": len(result.snapshot.spots),
        "segments": len(result.snapshot.segments),
    }
