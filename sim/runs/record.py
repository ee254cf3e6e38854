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
``spr patrol --record`` writes one such log per patrol of a timeline the same way."""

from __future__ import annotations

import contextlib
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


class _FrameLog:
    """A frame hook that writes every frame to a :class:`robot.logwriter.LogWriter`."""

    def __init__(self, log: Path, fmt: str) -> None:
        from robot.logwriter import LogWriter

        self.writer = LogWriter(log, fmt)
        self.frames = 0

    def __call__(self, frame) -> None:
        self.writer.write_frame(frame)
        self.frames += 1

    def discard(self) -> None:
        """No half-written log: drop the temporary file."""
        import shutil

        self.writer._writer.close()
        if self.writer._tmp.is_dir():
            shutil.rmtree(self.writer._tmp, ignore_errors=True)
        else:
            self.writer._tmp.unlink(missing_ok=True)


@contextlib.contextmanager
def recording(log: Path, fmt: str = "mcap") -> Iterator[_FrameLog]:
    """Yield a frame hook writing to ``log``; the log is in place when the block ends, and nothing is
    left of it when the block fails."""
    log = Path(log)
    log.parent.mkdir(parents=True, exist_ok=True)
    hook = _FrameLog(log, fmt)
    try:
        yield hook
    except BaseException:
        hook.discard()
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


def record(sc, log: Path, fmt: str = "mcap", progress=None) -> dict:
    """Simulate ``sc``, write the log and its two sidecars; returns a small summary."""
    from sim.runs.patrol import simulate

    log = Path(log)
    with recording(log, fmt) as hook:
        result = simulate(sc, progress=progress, frame_hook=hook)
    write_sidecars(sc, result, log)
    return {
        "frames": hook.frames,
        "sim_time": result.sim_time,
        "wall_time": result.wall_time,
        "spots": len(result.snapshot.spots),
        "segments": len(result.snapshot.segments),
    }
