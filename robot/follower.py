"""Path following: a :class:`Path` with arc length and projection, a curvature-limited speed profile,
pure pursuit and Stanley steering.

All poses are of ``base_link`` (rear-axle centre) in ``map``; steering angles are bicycle angles [rad],
left positive; cross-track error is signed, positive when the robot is LEFT of the path.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np
from pydantic import Field

from perception.geometry import Pose2, drop_repeated_points, wrap_angle
from robot.config import Strict
from robot.kinematics import clamp

__all__ = [
    "FollowerConfig",
    "Path",
    "Projection",
    "PurePursuit",
    "Stanley",
    "SteerCommand",
    "cross_track_error",
    "fillet_corners",
    "make_follower",
    "speed_profile",
]


# --------------------------------------------------------------------------------------------- path
@dataclass(frozen=True)
class Projection:
    """Nearest point on a path: s [m] arc length, point (2,) [m], heading [rad], cross_track [m] (left +),
    curvature [1/m] at s, segment index."""

    s: float
    point: np.ndarray
    heading: float
    cross_track: float
    curvature: float
    index: int


class Path:
    """A polyline path in ``map`` with cumulative arc length, headings and curvature.

    points: (N,2) [m], N >= 2, consecutive duplicates dropped. Curvature [1/m] is the heading change per
    arc length at each vertex (central differences), linearly interpolated in between.
    """

    def __init__(self, points: np.ndarray):
        pts = drop_repeated_points(points)
        if len(pts) < 2:
            raise ValueError("a path needs at least two distinct points")
        self.points = pts
        seg = np.diff(pts, axis=0)
        self.seg_len = np.linalg.norm(seg, axis=1)
        self.seg_dir = seg / self.seg_len[:, None]
        self.seg_heading = np.arctan2(seg[:, 1], seg[:, 0])
        self.s = np.concatenate(([0.0], np.cumsum(self.seg_len)))
        # vertex curvature: heading change between neighbouring segments over the mean of their lengths
        k = np.zeros(len(pts))
        if len(pts) > 2:
            dpsi = wrap_angle(np.diff(self.seg_heading))
            k[1:-1] = dpsi / (0.5 * (self.seg_len[:-1] + self.seg_len[1:]))
            k[0], k[-1] = k[1], k[-2]
        self.vertex_curvature = k

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def _locate(self, s: float) -> tuple[int, float]:
        s = min(max(float(s), 0.0), self.length)
        i = min(max(int(np.searchsorted(self.s, s, side="right")) - 1, 0), len(self.seg_len) - 1)
        return i, s - self.s[i]

    def points_at(self, s: np.ndarray) -> np.ndarray:
        """(N,2) points [m] at the arc lengths s (N,), clamped to the path's ends."""
        s = np.clip(np.asarray(s, dtype=float), 0.0, self.length)
        return np.column_stack(
            (np.interp(s, self.s, self.points[:, 0]), np.interp(s, self.s, self.points[:, 1]))
        )

    def point_at(self, s: float) -> np.ndarray:
        """Point [m] at arc length s; beyond the ends it extends along the end segments."""
        if s > self.length:
            return self.points[-1] + (s - self.length) * self.seg_dir[-1]
        if s < 0.0:
            return self.points[0] + s * self.seg_dir[0]
        i, ds = self._locate(s)
        return self.points[i] + ds * self.seg_dir[i]

    def heading_at(self, s: float) -> float:
        return float(self.seg_heading[self._locate(s)[0]])

    def curvature_at(self, s: float) -> float:
        return float(np.interp(min(max(s, 0.0), self.length), self.s, self.vertex_curvature))

    def project(self, p, s_hint: float | None = None, window: float = math.inf) -> Projection:
        """Nearest point to p (2,) [m]; with s_hint only segments within ±window [m] of arc length are
        searched (keeps the projection on the right pass of a route that revisits a place)."""
        p = np.asarray(p, dtype=float)
        lo, hi = 0, len(self.seg_len)
        if s_hint is not None and math.isfinite(window):
            lo = max(0, int(np.searchsorted(self.s, s_hint - window, side="right")) - 1)
            hi = min(len(self.seg_len), int(np.searchsorted(self.s, s_hint + window, side="left")) + 1)
            hi = max(hi, lo + 1)
        a = self.points[lo:hi]
        d = self.seg_dir[lo:hi]
        rel = p - a
        tt = np.clip(np.einsum("ij,ij->i", rel, d), 0.0, self.seg_len[lo:hi])
        foot = a + tt[:, None] * d
        dist2 = np.sum((p - foot) ** 2, axis=1)
        j = int(np.argmin(dist2))
        i = lo + j
        cross = float(d[j, 0] * rel[j, 1] - d[j, 1] * rel[j, 0])  # z of dir × (p - a): left positive
        s = float(self.s[i] + tt[j])
        return Projection(s, foot[j], float(self.seg_heading[i]), cross, self.curvature_at(s), i)

    def resample(self, ds: float) -> Path:
        """The same path with vertices every ds [m] (the ends kept)."""
        n = max(2, int(math.ceil(self.length / ds)) + 1)
        return Path(self.points_at(np.linspace(0.0, self.length, n)))


def cross_track_error(path: Path, points: np.ndarray) -> np.ndarray:
    """Signed distance [m] (left +) of each of the (N,2) points to the nearest point of ``path``."""
    return np.array([path.project(p).cross_track for p in np.asarray(points, dtype=float).reshape(-1, 2)])


def fillet_corners(waypoints: np.ndarray, radius: float, ds: float = 0.1) -> Path:
    """A drivable path through waypoints (N,2) [m]: each interior corner is replaced by a circular arc of
    ``radius`` [m] tangent to both legs (shrunk where the legs are too short), sampled every ds [m]."""
    w = drop_repeated_points(waypoints)
    if len(w) < 2:
        raise ValueError("need at least two distinct waypoints")
    out = [w[0]]
    prev_cut = 0.0
    for i in range(1, len(w) - 1):
        a, b, c = w[i - 1], w[i], w[i + 1]
        u1 = (b - a) / np.linalg.norm(b - a)
        u2 = (c - b) / np.linalg.norm(c - b)
        turn = math.atan2(u1[0] * u2[1] - u1[1] * u2[0], float(u1 @ u2))
        if abs(turn) < 1e-6:
            prev_cut = 0.0
            continue
        half = abs(turn) / 2.0
        avail = min(np.linalg.norm(b - a) - prev_cut, np.linalg.norm(c - b) / 2.0)
        r = min(radius, max(avail, 0.0) / math.tan(half)) if math.tan(half) > 1e-9 else radius
        cut = r * math.tan(half)
        if abs(turn) > math.pi - 1e-3 or cut < 1e-6:  # a U-turn in place: keep the vertex
            out.append(b)
            prev_cut = 0.0
            continue
        p1 = b - cut * u1
        sign = 1.0 if turn > 0 else -1.0
        centre = p1 + sign * r * np.array([-u1[1], u1[0]])
        a0 = math.atan2(p1[1] - centre[1], p1[0] - centre[0])
        n = max(2, int(math.ceil(r * abs(turn) / ds)) + 1)
        for ang in np.linspace(a0, a0 + turn, n):
            out.append(centre + r * np.array([math.cos(ang), math.sin(ang)]))
        prev_cut = cut
    out.append(w[-1])
    return Path(np.array(out)).resample(ds)


def speed_profile(
    path: Path,
    v_max: float,
    a_lat_max: float,
    accel: float,
    decel: float,
    v_start: float = 0.0,
    v_end: float = 0.0,
    curvature_window: float = 1.0,
) -> np.ndarray:
    """Speed [m/s] at each path vertex: min(v_max, sqrt(a_lat_max / |κ|)), then forward (accel [m/s²]) and
    backward (decel [m/s²]) passes so the robot can reach every limit; starts at v_start, ends at v_end.

    κ is the largest |curvature| within ±curvature_window/2 [m] of arc length, so a turn is entered
    already slow."""
    s = path.s
    k = np.abs(path.vertex_curvature)
    if curvature_window > 0 and len(s) > 2:
        kk = np.empty_like(k)
        for i in range(len(s)):
            lo = np.searchsorted(s, s[i] - curvature_window / 2, side="left")
            hi = np.searchsorted(s, s[i] + curvature_window / 2, side="right")
            kk[i] = k[lo:hi].max()
        k = kk
    v = np.minimum(v_max, np.sqrt(a_lat_max / np.maximum(k, 1e-9)))
    v[0] = min(v[0], max(v_start, 0.0))
    v[-1] = min(v[-1], v_end)
    ds = np.diff(s)
    for i in range(1, len(v)):
        v[i] = min(v[i], math.sqrt(v[i - 1] ** 2 + 2 * accel * ds[i - 1]))
    for i in range(len(v) - 2, -1, -1):
        v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + 2 * decel * ds[i]))
    return v


# --------------------------------------------------------------------------------------------- steering
class FollowerConfig(Strict):
    """Path follower and speed-profile parameters."""

    method: Literal["pure_pursuit", "stanley"] = "pure_pursuit"
    lookahead_min: float = Field(0.6, gt=0.0, description="[m] pure pursuit look-ahead at standstill")
    lookahead_gain: float = Field(0.35, ge=0.0, description="[s] look-ahead added per m/s of speed")
    lookahead_max: float = Field(4.0, gt=0.0, description="[m]")
    stanley_gain: float = Field(
        2.0, gt=0.0, description="[1/s] cross-track gain k of atan(k e / (v + v_soft))"
    )
    stanley_softening: float = Field(0.5, gt=0.0, description="[m/s] v_soft")
    curvature_feedforward: bool = Field(
        False, description="Stanley: add atan(L κ) of the path (kinematic steady state needs none)"
    )
    v_max: float = Field(1.0, gt=0.0, le=10.0, description="[m/s] cruise speed on the route")
    a_lat_max: float = Field(0.8, gt=0.0, description="[m/s²] lateral acceleration limit in turns")
    accel: float = Field(0.6, gt=0.0, description="[m/s²] acceleration limit of the profile")
    decel: float = Field(0.8, gt=0.0, description="[m/s²] deceleration limit of the profile")
    corner_radius: float = Field(2.5, gt=0.0, description="[m] fillet radius for route corners")
    path_ds: float = Field(0.1, gt=0.0, le=1.0, description="[m] path vertex spacing")
    projection_window: float = Field(3.0, gt=0.0, description="[m] ± arc length searched around the last s")


@dataclass(frozen=True)
class SteerCommand:
    """steer [rad]; s [m] progress of the rear axle on the path; cross_track [m] (left +) of the rear
    axle; target (2,) [m] the look-ahead (pure pursuit) or front-axle foot point (Stanley)."""

    steer: float
    s: float
    cross_track: float
    target: np.ndarray


class Follower(Protocol):
    def steer(self, pose: Pose2, v: float, path: Path, s_hint: float | None = None) -> SteerCommand: ...


class PurePursuit:
    """Pure pursuit on the rear axle: δ = atan(2 L sin α / L_d), L_d = clip(L_min + k v, L_min, L_max),
    α the bearing of the look-ahead point (path point L_d ahead of the rear axle's projection)."""

    def __init__(self, cfg: FollowerConfig, wheelbase: float, max_steer: float):
        self.cfg, self.L, self.max_steer = cfg, wheelbase, max_steer

    def steer(self, pose: Pose2, v: float, path: Path, s_hint: float | None = None) -> SteerCommand:
        c = self.cfg
        proj = path.project((pose.x, pose.y), s_hint, c.projection_window)
        ld = min(max(c.lookahead_min + c.lookahead_gain * abs(v), c.lookahead_min), c.lookahead_max)
        target = path.point_at(proj.s + ld)
        local = pose.inverse_transform_points(target[None])[0]
        dist = float(np.hypot(*local))
        alpha = math.atan2(local[1], local[0])
        delta = math.atan2(2.0 * self.L * math.sin(alpha), max(dist, 1e-6))
        return SteerCommand(clamp(delta, self.max_steer), proj.s, proj.cross_track, target)


class Stanley:
    """Stanley on the front axle: δ = ψ_e + atan(-k e_f / (v + v_soft)) [+ atan(L κ)],
    e_f the signed cross-track error of the front-axle centre, ψ_e the path heading minus yaw."""

    def __init__(self, cfg: FollowerConfig, wheelbase: float, max_steer: float):
        self.cfg, self.L, self.max_steer = cfg, wheelbase, max_steer

    def steer(self, pose: Pose2, v: float, path: Path, s_hint: float | None = None) -> SteerCommand:
        c = self.cfg
        rear = path.project((pose.x, pose.y), s_hint, c.projection_window)
        front_xy = (pose.x + self.L * math.cos(pose.yaw), pose.y + self.L * math.sin(pose.yaw))
        front = path.project(front_xy, rear.s + self.L, c.projection_window)
        heading = front.heading
        if (
            front.s >= path.length - 1e-9
        ):  # past the end: keep the last heading, measure against its extension
            heading = float(path.seg_heading[-1])
        psi_e = float(wrap_angle(heading - pose.yaw))
        delta = psi_e + math.atan2(-c.stanley_gain * front.cross_track, abs(v) + c.stanley_softening)
        if c.curvature_feedforward:
            delta += math.atan(self.L * front.curvature)
        return SteerCommand(clamp(delta, self.max_steer), rear.s, rear.cross_track, front.point)


def make_follower(cfg: FollowerConfig, wheelbase: float, max_steer: float) -> Follower:
    return (PurePursuit if cfg.method == "pure_pursuit" else Stanley)(cfg, wheelbase, max_steer)
