"""Shared geometry: angle wrapping, SE(2) poses, planar rings and boxes, 3D mounts, camera intrinsics.

Frames follow REP-103/105: x forward, y left, z up; ``base_link`` is the rear-axle centre on the ground.
A *mount* is the pose of a sensor body frame in ``base_link``; the sensor body frame uses the same axes
(x along the sensor's viewing direction, y left, z up). Positive pitch tilts x downwards (REP-103).
Every module that needs these lives on this one definition (``mapping`` and ``robot`` import it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def wrap_angle(a):
    """Wrap an angle [rad] (scalar or array) to (-pi, pi]."""
    if isinstance(a, float | int):  # Python's float % is numpy's mod (fmod, then the divisor's sign)
        return math.pi - (math.pi - float(a)) % (2.0 * math.pi)
    r = np.pi - np.mod(np.pi - np.asarray(a, dtype=float), 2.0 * np.pi)
    return float(r) if r.ndim == 0 else r


@dataclass(frozen=True)
class Pose2:
    """Planar pose: x [m], y [m], yaw [rad] of a child frame in its parent frame."""

    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0

    def compose(self, other: Pose2) -> Pose2:
        """self ∘ other: ``other`` expressed in self's parent frame."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return Pose2(
            float(self.x + c * other.x - s * other.y),
            float(self.y + s * other.x + c * other.y),
            float(wrap_angle(self.yaw + other.yaw)),
        )

    def inverse(self) -> Pose2:
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return Pose2(
            float(-c * self.x - s * self.y), float(s * self.x - c * self.y), float(wrap_angle(-self.yaw))
        )

    def transform_points(self, pts: np.ndarray) -> np.ndarray:
        """Map (N,2) points from the child frame into the parent frame."""
        pts = np.asarray(pts, dtype=float).reshape(-1, 2)
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return np.column_stack(
            (self.x + c * pts[:, 0] - s * pts[:, 1], self.y + s * pts[:, 0] + c * pts[:, 1])
        )

    def inverse_transform_points(self, pts: np.ndarray) -> np.ndarray:
        """Map (N,2) points from the parent frame into the child frame (inverse of ``transform_points``)."""
        pts = np.asarray(pts, dtype=float).reshape(-1, 2) - (self.x, self.y)
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return np.column_stack((c * pts[:, 0] + s * pts[:, 1], -s * pts[:, 0] + c * pts[:, 1]))

    def as_array(self) -> np.ndarray:
        return np.array([self.x, self.y, self.yaw])


def drop_repeated_points(xy, tol: float = 1e-9) -> np.ndarray:
    """The (N,2) polyline ``xy`` [m] without the points that lie within ``tol`` [m] of the point before
    them in ``xy`` (the first point is always kept)."""
    a = np.asarray(xy, dtype=float).reshape(-1, 2)
    keep = np.ones(len(a), dtype=bool)
    keep[1:] = np.linalg.norm(np.diff(a, axis=0), axis=1) > tol
    return a[keep]


def signed_area(xy) -> float:
    """Shoelace area of an (N,2) ring (open or closed), in the squared unit of ``xy`` ([m²] for a ring in
    metres); > 0 when the ring runs counter-clockwise."""
    a = np.asarray(xy, dtype=float)
    x, y = a[:, 0], a[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def ccw(ring) -> np.ndarray:
    """The (N,2) ring counter-clockwise: itself if its signed area is positive, else a reversed copy."""
    a = np.asarray(ring, dtype=float)
    return a if signed_area(a) > 0 else a[::-1].copy()


def box_corners(center, yaw: float, length: float, width: float) -> np.ndarray:
    """(4,2) corners [m] of a ``length`` × ``width`` [m] box centred at ``center`` (2,) [m], its length
    along ``yaw`` [rad]; counter-clockwise from the rear-right corner (rear-right, front-right, front-left,
    rear-left), so the first edge runs along the right side from rear to front."""
    c, s = math.cos(yaw), math.sin(yaw)
    local = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]]) * [length, width]
    return np.asarray(center, float) + local @ np.array([[c, s], [-s, c]])


def rot_rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Rotation matrix R = Rz(yaw) Ry(pitch) Rx(roll) (fixed-axis XYZ, as REP-103 / ROS tf)."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return rz @ ry @ rx


@dataclass(frozen=True)
class Mount:
    """Pose of a sensor body frame in ``base_link``: position x, y, z [m]; roll, pitch, yaw [rad].

    Positive pitch points the sensor's x axis down towards the ground.
    """

    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    roll: float = 0.0
    pitch: float = 0.0
    yaw: float = 0.0

    @property
    def rotation(self) -> np.ndarray:
        """3x3 rotation taking sensor-body vectors into ``base_link``."""
        return rot_rpy(self.roll, self.pitch, self.yaw)

    @property
    def translation(self) -> np.ndarray:
        return np.array([self.x, self.y, self.z])

    def matrix(self) -> np.ndarray:
        """4x4 homogeneous transform base_link <- sensor body."""
        t = np.eye(4)
        t[:3, :3] = self.rotation
        t[:3, 3] = self.translation
        return t


# Optical frame (z forward, x right, y down) expressed in the REP-103 camera body frame (x fwd, y left, z up).
R_BODY_FROM_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics [px] with OpenCV's radial/tangential distortion (k1, k2, p1, p2, k3)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)

    @classmethod
    def from_fov(
        cls, width: int, height: int, hfov_deg: float, dist=(0.0, 0.0, 0.0, 0.0, 0.0)
    ) -> CameraIntrinsics:
        """Square pixels; fx from the horizontal field of view [deg]; principal point at the image centre."""
        fx = (width / 2.0) / np.tan(np.radians(hfov_deg) / 2.0)
        return cls(
            width, height, fx, fx, (width - 1) / 2.0, (height - 1) / 2.0, tuple(float(d) for d in dist)
        )

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def vfov(self) -> float:
        """Vertical field of view [rad]."""
        return 2.0 * np.arctan((self.height / 2.0) / self.fy)

    def scaled(self, width: int, height: int) -> CameraIntrinsics:
        """Intrinsics of the same camera resampled to width x height (pixel centres kept consistent)."""
        sx, sy = width / self.width, height / self.height
        return CameraIntrinsics(
            width,
            height,
            self.fx * sx,
            self.fy * sy,
            (self.cx + 0.5) * sx - 0.5,
            (self.cy + 0.5) * sy - 0.5,
            self.dist,
        )
