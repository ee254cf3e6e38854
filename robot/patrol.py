"""Patrol driving: follow a route of waypoints for N repeated laps, report progress.

The route (N,2) [m] in ``map`` (the lot's proposed route or a scenario's) is turned into one drivable
path: corners filleted, the route closed back to its start when ``loop`` is set, and unrolled ``laps``
times, so the speed profile slows for every turn and brings the robot to a stop at the goal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import Field

from perception.geometry import Pose2
from robot.config import Strict
from robot.follower import FollowerConfig, Path, fillet_corners, make_follower, speed_profile

__all__ = ["PatrolConfig", "PatrolDriver", "PatrolProgress", "PatrolSetpoints"]


class PatrolConfig(Strict):
    laps: int = Field(1, ge=1, le=1000, description="repeated patrols of the route (needs loop)")
    loop: bool = Field(True, description="close the route back to its first waypoint for each lap")
    goal_tolerance: float = Field(0.3, gt=0.0, description="[m] arc length left at which the patrol is done")
    creep_speed: float = Field(0.25, ge=0.0, description="[m/s] least set-point before the goal (no stall)")
    follower: FollowerConfig = FollowerConfig()


@dataclass(frozen=True)
class PatrolProgress:
    """fraction in [0, 1] of all laps; lap: 0-based current lap; distance [m] along the unrolled path;
    total [m]; cross_track [m] (left +) of the last update; done."""

    fraction: float
    lap: int
    laps: int
    distance: float
    total: float
    cross_track: float
    done: bool


@dataclass(frozen=True)
class PatrolSetpoints:
    """speed [m/s] and steer [rad] set-points for the low-level loops."""

    speed: float
    steer: float


class PatrolDriver:
    """Drives ``route`` with the configured follower; ``update`` once per control tick."""

    def __init__(
        self,
        route: np.ndarray,
        config: PatrolConfig = PatrolConfig(),
        wheelbase: float = 0.85,
        max_steer: float = np.radians(35.0),
    ):
        route = np.asarray(route, dtype=float).reshape(-1, 2)
        if len(route) < 2:
            raise ValueError("a patrol route needs at least two waypoints")
        if not config.loop and config.laps > 1:
            raise ValueError("laps > 1 needs a loop route (patrol.loop = true)")
        self.cfg = config
        f = config.follower
        lap_pts = route
        if config.loop and np.linalg.norm(route[0] - route[-1]) > 1e-6:
            lap_pts = np.vstack((route, route[:1]))
        if config.loop and config.laps > 1:
            unrolled = np.vstack([lap_pts] + [lap_pts[1:]] * (config.laps - 1))
        else:
            unrolled = lap_pts
        self.path: Path = fillet_corners(unrolled, f.corner_radius, f.path_ds)
        self.lap_length = self.path.length / (config.laps if config.loop else 1)
        self.speeds = speed_profile(self.path, f.v_max, f.a_lat_max, f.accel, f.decel)
        self.follower = make_follower(f, wheelbase, max_steer)
        self._s: float | None = None
        self._cross = 0.0
        self._done = False

    @property
    def done(self) -> bool:
        return self._done

    def start_pose(self) -> Pose2:
        """Pose at the start of the path (on it, facing along it)."""
        p = self.path.points[0]
        return Pose2(float(p[0]), float(p[1]), self.path.heading_at(0.0))

    def update(self, pose: Pose2, v_measured: float) -> PatrolSetpoints:
        """Set-points from the current pose estimate [m, m, rad] and measured speed [m/s]."""
        if self._done:
            return PatrolSetpoints(0.0, 0.0)
        cmd = self.follower.steer(pose, v_measured, self.path, self._s)
        # progress never runs backwards (a projection may jitter by a few mm)
        self._s = cmd.s if self._s is None else max(self._s, cmd.s)
        self._cross = cmd.cross_track
        left = self.path.length - self._s
        if left <= self.cfg.goal_tolerance:
            self._done = True
            return PatrolSetpoints(0.0, cmd.steer)
        v = float(np.interp(self._s, self.path.s, self.speeds))
        return PatrolSetpoints(max(v, self.cfg.creep_speed), cmd.steer)

    def path_ahead(self, pose: Pose2, length: float = 8.0, ds: float = 0.25) -> np.ndarray:
        """The next ``length`` [m] of the path from the current progress, as (M,2) [m] in ``base_link``
        (for the safety layer's obstacle corridor)."""
        s0 = self._s or 0.0
        s = np.arange(s0, min(s0 + length, self.path.length) + ds, ds)
        return pose.inverse_transform_points(self.path.points_at(s))

    def progress(self) -> PatrolProgress:
        s = self._s or 0.0
        total = self.path.length
        laps = self.cfg.laps if self.cfg.loop else 1
        lap = min(int(s // self.lap_length), laps - 1)
        return PatrolProgress(min(1.0, s / total), lap, laps, s, total, self._cross, self._done)
