"""``spr record``: a sim patrol written to a ROS log, for the replay backend.

The patrol runs exactly as in ``spr run`` (:func:`sim.runs.patrol.simulate`); every :class:`SensorFrame`
the stack received — camera images, both laser scanners (the vertical LRF's with its intensities),
IMU, GNSS, wheel and steering encoders — is written with :class:`robot.logwriter.LogWriter`
(:func:`recording`). Beside the log go (:func:`write_sidecars`)

* ``<log>.robot.toml`` — a ``robot.toml`` (:mod:`robot.runner`) with the scenario's robot and stack
  config, origin, route and start pose, so that
  ``spr robot run --config <log>.robot.toml --backend replay --log <log>`` replays the run through the
  same stack;
* ``<log>.map.geojson`` — the map the sim run produced, to compare the replayed map with.

(``<log>`` without a ``.bag`` suffix.) Commands the stack sends on replay go nowhere: the log sets the
motion, so with deterministic perception and mapping the replayed map equals the recorded one.
``spr patrol --record`` writes one such log per patrol of a timeline the same way.

The log is stamped with the wall-clock time the run stands for (:func:`log_epoch`): the scenario's date
(``timeline.year``, ``timeline.day_of_year``) at the patrol's time of day (the first of the timeline for
``spr record``, each patrol's own for ``spr patrol --record``)."""

from __future__ import annotations

import contextlib
import datetime
import math
from collections.abc import Iterator
from pathlib import Path


def sidecar(log: Path, what: str) -> Path:
    """``<log>.<what>`` with a ``.bag`` suffix dropped (``run.bag`` -> ``run.robot.toml``)."""
    base = log.with_suffix("") if log.suffix == ".bag" else log
    return base.with_name(f"{base.name}.{what}")


def run_config_text(sc, lot, note: str = "") -> str:
    """The ``robot.toml`` that replays a recording of scenario ``sc`` on ``lot``; ``note``: more comment
    lines for its head."""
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
    head += "".join(f"# {line}\n" for line in note.splitlines())
    return head + dump_toml(cfg)


def log_epoch(sc, time_of_day_s: float) -> float:
    """Unix time [s] (whole seconds) of sim time 0 of a patrol of scenario ``sc`` that starts at
    ``time_of_day_s`` [s after midnight of the scenario's day]. The scenario's clock is local mean solar
    time at its origin, the clock the sun follows (:func:`sim.world.timeline.sun_position`): UTC is that
    minus the origin's longitude at 4 min per degree."""
    t = sc.timeline
    day = datetime.datetime(t.year, 1, 1, tzinfo=datetime.UTC) + datetime.timedelta(days=t.day_of_year - 1)
    return float(round(day.timestamp() + time_of_day_s - 240.0 * sc.origin.lon))


def first_patrol_time(sc) -> float:
    """[s after midnight] the scenario's first patrol starts (``timeline.times[0]`` or ``start_time``)."""
    from sim.world.timeline import parse_clock

    t = sc.timeline
    return parse_clock(t.times[0], "timeline.times[0]") if t.times else parse_clock(t.start_time)


class _FrameLog:
    """A frame hook that writes every frame to a :class:`robot.logwriter.LogWriter`."""

    def __init__(self, log: Path, fmt: str, **writer) -> None:
        from robot.logwriter import LogWriter

        self.writer = LogWriter(log, fmt, **writer)
        self.frames = 0

    def __call__(self, frame) -> None:
        self.writer.write_frame(frame)
        self.frames += 1


@contextlib.contextmanager
def recording(
    sc, log: Path, fmt: str = "mcap", time_of_day_s: float | None = None, compress: str = "none"
) -> Iterator[_FrameLog]:
    """Yield a frame hook writing a run of scenario ``sc`` to ``log`` (its sensor frames on /tf_static,
    stamped from ``time_of_day_s``, default the first patrol's: :func:`log_epoch`); the log is in place
    when the block ends, and nothing is left of it when the block fails."""
    from robot.logwriter import sensor_frames

    tod = first_patrol_time(sc) if time_of_day_s is None else time_of_day_s
    hook = _FrameLog(
        Path(log), fmt, mounts=sensor_frames(sc.robot), clock_offset=log_epoch(sc, tod), compress=compress
    )
    try:
        yield hook
    except BaseException:
        hook.writer.discard()
        raise
    hook.writer.close()


def write_sidecars(sc, result, log: Path, note: str = "") -> None:
    """``<log>.robot.toml`` (replays the log through the same stack) and ``<log>.map.geojson`` (the map
    the sim run made) for the run ``result`` (:class:`sim.runs.patrol.RunResult`) of scenario ``sc``."""
    from mapping import geojson
    from mapping.geo import LocalProjection
    from robot.stack import map_collection
    from sim.runs.outputs import atomic_write_text

    proj = LocalProjection(sc.origin.lat, sc.origin.lon)
    atomic_write_text(sidecar(log, "robot.toml"), run_config_text(sc, result.lot, note))
    atomic_write_text(sidecar(log, "map.geojson"), geojson.dumps(map_collection(result.snapshot, proj)))


def record(sc, log: Path, fmt: str = "mcap", progress=None, compress: str = "none") -> dict:
    """Simulate ``sc``, write the log and its two sidecars; returns a small summary."""
    from sim.runs.patrol import simulate

    log = Path(log)
    with recording(sc, log, fmt, compress=compress) as hook:
        result = simulate(sc, progress=progress, frame_hook=hook)
    write_sidecars(sc, result, log)
    return {
        "frames": hook.frames,
        "sim_time": result.sim_time,
        "wall_time": result.wall_time,
        "spots": len(result.snapshot.spots),
        "segments": len(result.snapshot.segments),
    }
