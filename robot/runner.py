"""``robot.toml``: everything ``spr robot run`` needs, and the loop that runs the stack on a backend.

One file holds the :class:`robot.config.RobotConfig` (mounts, intrinsics, gains — the same section a
scenario has), the devices' ports (:class:`robot.real.RealConfig`), the replay topic map (optional;
a log written by ``spr record`` needs none), the :class:`robot.stack.StackConfig`, the map origin,
the patrol route and the start pose. It is validated by :func:`robot.config.load_toml`: an unknown key
or a bad value is a one-line :class:`ConfigError` naming file and field.

Route: ``route.waypoints = [[x, y], ...]`` in local metres (x east, y north of the origin), or
``route.file``: a CSV of ``x,y`` lines [m] or a GeoJSON file whose first LineString is the route in
WGS84 lon/lat (a path relative to the TOML file).

:func:`run_stack` is the control loop of every backend: read → stack.step → send → sleep one tick.
On a log (:class:`TickReplay`) the ticks are whole multiples of ``robot.control.dt`` and every message
stamped up to a tick (within 1 µs) belongs to that tick, so a log written from a sim run is fed to the
stack tick for tick as the sim fed it.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import Field, model_validator

from perception.geometry import Pose2
from robot.config import ConfigError, OriginConfig, RobotConfig, Strict, load_toml
from robot.faults import FaultConfig, check_faults
from robot.hal import SensorFrame
from robot.real import RealConfig
from robot.replay import ReplayConfig
from robot.stack import StackConfig, camera_mounts

TICK_SLACK = 1e-6  # [s] log stamps are nanoseconds; a message at a tick belongs to it despite rounding


class RouteConfig(Strict):
    waypoints: tuple[tuple[float, float], ...] = Field((), description="[m] local x, y of the route")
    file: str = Field("", description="CSV (x,y [m]) or GeoJSON LineString (lon/lat) route file")

    @model_validator(mode="after")
    def _one_source(self) -> RouteConfig:
        if bool(self.waypoints) == bool(self.file):
            raise ValueError("give exactly one of route.waypoints or route.file")
        if self.waypoints and len(self.waypoints) < 2:
            raise ValueError(f"route.waypoints needs at least 2 points, got {len(self.waypoints)}")
        return self


class StartPose(Strict):
    """Where the robot starts in the map frame: x, y [m], yaw [deg] (counter-clockwise from east)."""

    x: float = 0.0
    y: float = 0.0
    yaw_deg: float = 0.0

    def pose(self) -> Pose2:
        return Pose2(self.x, self.y, math.radians(self.yaw_deg))


class RobotRunConfig(Strict):
    name: str = "spr"
    robot: RobotConfig = RobotConfig()
    stack: StackConfig = StackConfig()
    real: RealConfig = RealConfig()
    replay: ReplayConfig | None = Field(None, description="topic map of the log; none = a log of spr record")
    replay_mounts_from_robot: bool = Field(True, description="sensor mounts on replay come from [robot]")
    origin: OriginConfig = OriginConfig()
    route: RouteConfig | None = Field(
        None, description="the patrol route; the real robot needs one, a log is replayed with or without"
    )
    start: StartPose = StartPose()
    duration_s: float = Field(0.0, ge=0.0, description="[s] stop after this long; 0 = patrol end / log end")
    faults: tuple[FaultConfig, ...] = Field(
        (), description="faults injected on the replay backend ([[faults]], as in a scenario)"
    )

    @model_validator(mode="after")
    def _cameras_of_the_robot(self) -> RobotRunConfig:
        camera_mounts(self.robot, self.stack)
        cameras = [c.name for c in self.robot.sensors.cameras if c.enabled]
        check_faults(self.faults, cameras, self.duration_s or None)
        return self


def load_run_config(path: str | Path, overrides: dict[str, Any] | None = None) -> RobotRunConfig:
    cfg = load_toml(RobotRunConfig, path, overrides)
    if cfg.route is not None and cfg.route.file:  # a bad route file fails before any device is opened
        try:
            load_route(cfg, Path(path).parent)
        except ConfigError as err:
            raise ConfigError(f"{path}: {err}") from None
    return cfg


def load_route(cfg: RobotRunConfig, base: Path = Path(".")) -> np.ndarray | None:
    """(N, 2) route [m] in the map frame, or None when the file gives none."""
    if cfg.route is None:
        return None
    if cfg.route.waypoints:
        return np.asarray(cfg.route.waypoints, dtype=float)
    path = Path(cfg.route.file)
    path = path if path.is_absolute() else base / path
    if not path.is_file():
        raise ConfigError(f"route.file: {path}: no such file")
    try:
        if path.suffix.lower() in (".geojson", ".json"):
            from mapping.geo import LocalProjection

            data = json.loads(path.read_text())
            feats = data.get("features", [data]) if isinstance(data, dict) else []
            lines = [
                f["geometry"]["coordinates"]
                for f in feats
                if isinstance(f, dict) and (f.get("geometry") or {}).get("type") == "LineString"
            ]
            if not lines:
                raise ConfigError(f"route.file: {path}: no LineString feature")
            lonlat = np.asarray(lines[0], dtype=float)[:, :2]
            pts = LocalProjection(cfg.origin.lat, cfg.origin.lon).to_local(lonlat)
        else:
            with path.open(newline="") as fh:
                rows = [r for r in csv.reader(fh) if r and not r[0].lstrip().startswith("#")]
            if rows and not _is_number(rows[0][0]):
                rows = rows[1:]  # header
            pts = np.asarray([[float(r[0]), float(r[1])] for r in rows], dtype=float)
    except (ValueError, IndexError, KeyError, TypeError) as err:
        if isinstance(err, ConfigError):
            raise
        raise ConfigError(f"route.file: {path}: not a route ({type(err).__name__}: {err})") from None
    if len(pts) < 2 or not np.all(np.isfinite(pts)):
        raise ConfigError(f"route.file: {path}: needs at least 2 finite points, got {len(pts)}")
    return pts


def _is_number(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def replay_config(cfg: RobotRunConfig) -> ReplayConfig:
    """The replay topic map: ``[replay]`` or the one of a log written by ``spr record``; with
    ``replay_mounts_from_robot`` the sensor mounts (and encoder scaling) come from ``[robot]``."""
    from robot.logwriter import recorded_log_config

    s = cfg.robot.sensors
    cams = tuple(c.name for c in s.cameras if c.enabled)
    rc = cfg.replay or recorded_log_config(cams, tuple(c.name for c in s.cameras if c.enabled and c.depth))
    if not cfg.replay_mounts_from_robot:
        return rc
    return rc.model_copy(
        update={
            "imu_mount": s.imu.mount,
            "lidar_mount": s.lidar.mount,
            "lrf_mount": s.lrf.mount,
            "camera_mounts": {c.name: c.mount for c in s.cameras} | dict(rc.camera_mounts),
            "counts_per_rev": cfg.robot.drive.encoder_counts_per_rev,
            "gear_ratio": cfg.robot.drive.gear_ratio,
        }
    )


class TickReplay:
    """A :class:`robot.replay.ReplayRobot` on the control-tick grid (see the module doc)."""

    def __init__(self, replay, dt: float) -> None:
        self.inner, self.dt = replay, dt
        self._t = math.floor(replay.clock() / dt + 1e-9) * dt
        self.inner.sleep_until(self._t + TICK_SLACK)

    @property
    def finished(self) -> bool:
        return self.inner.finished

    def clock(self) -> float:
        return self._t

    def read(self) -> SensorFrame:
        return dataclasses.replace(self.inner.read(), stamp=self._t)

    def send(self, cmd) -> None:
        self.inner.send(cmd)

    def sleep_until(self, t: float) -> None:
        self._t = t
        self.inner.sleep_until(t + TICK_SLACK)

    def close(self) -> None:
        self.inner.close()


@dataclasses.dataclass
class LoopResult:
    ticks: int
    sim_time: float  # [s] backend time covered
    stopped_by: str  # "patrol done", "log end", "duration", "interrupted"


def run_stack(
    robot,
    stack,
    dt: float,
    duration: float = 0.0,
    frame_hook: Callable[[SensorFrame], None] | None = None,
    progress: Callable[[float], None] | None = None,
    after_step: Callable[[SensorFrame, Any], None] | None = None,
    until_patrol_done: bool = True,
) -> LoopResult:
    """read → step → send → sleep until the next tick, until the patrol is done (unless
    ``until_patrol_done`` is off: a log is replayed to its end), the log ends (``robot.finished``) or
    ``duration`` [s] (0 = no limit) has passed; ``after_step(frame, stack)`` runs after each tick. A
    KeyboardInterrupt stops the loop after sending a stop command."""
    from robot.hal import ActuatorCommand

    t0 = t = robot.clock()
    ticks = 0
    why = "patrol done"
    next_progress = t
    try:
        while not (until_patrol_done and stack.done):
            if duration and t - t0 >= duration - 1e-9:
                why = "duration"
                break
            frame = robot.read()
            if frame_hook is not None:
                frame_hook(frame)
            cmd = stack.step(frame)
            if after_step is not None:
                after_step(frame, stack)
            robot.send(cmd)
            ticks += 1
            if getattr(robot, "finished", False):
                why = "log end"
                break
            t = t0 + ticks * dt  # not a running sum, which drifts off the tick grid
            robot.sleep_until(t)
            if progress is not None and t >= next_progress:
                progress(t - t0)
                next_progress += 1.0
    except KeyboardInterrupt:
        why = "interrupted"
    except BaseException:
        stack.close(consume=False)  # no perception worker outlives the loop
        raise
    try:
        robot.send(ActuatorCommand.stop(robot.clock()))  # the stop first: it does not wait for perception
    finally:
        stack.close()  # the frame a pipelined perception still has goes into the map
    return LoopResult(ticks, t - t0, why)
