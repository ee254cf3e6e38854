"""Small result types that perception produces and mapping consumes."""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from perception.geometry import box_corners


class SegClass(IntEnum):
    """Per-pixel classes of every segmenter (classical and CNN share them)."""

    GROUND = 0
    MARKING = 1
    VEHICLE = 2
    OTHER = 3


@dataclass(frozen=True)
class LineSegment:
    """One painted line: centre-line endpoints p0, p1 (x, y) [m] in ``frame``; paint width [m];
    support = how many detections (Hough fragments or map observations) back it; yellow = how yellow
    its paint looked, 0 (white) … 1 (yellow), -1 when no image saw it; seen = whether the frame it came
    from showed bare ground just beyond p0 and beyond p1 (the paint ends there, rather than the view, the
    bird's-eye region or something in front of it), False where that is not known."""

    p0: tuple[float, float]
    p1: tuple[float, float]
    width: float = 0.1
    support: int = 1
    frame: str = "base_link"
    yellow: float = -1.0
    seen: tuple[bool, bool] = (False, False)

    @property
    def color(self) -> str:
        """The paint's colour name: ``yellow`` when it looked yellow more than white, else ``white``."""
        return "yellow" if self.yellow >= 0.5 else "white"

    @property
    def length(self) -> float:
        return float(np.hypot(self.p1[0] - self.p0[0], self.p1[1] - self.p0[1]))

    @property
    def angle(self) -> float:
        """Direction [rad] of p0 -> p1."""
        return float(np.arctan2(self.p1[1] - self.p0[1], self.p1[0] - self.p0[0]))


def segment_arrays(segments) -> tuple[np.ndarray, ...]:
    """(p0, p1, length, u, normal) of a sequence of :class:`LineSegment` as arrays: the ends (N,2) [m],
    the lengths (N,), the unit directions p0 → p1 and their left normals (N,2) (a zero-length segment's
    direction is zero)."""
    p0 = np.array([sg.p0 for sg in segments], dtype=float).reshape(-1, 2)
    p1 = np.array([sg.p1 for sg in segments], dtype=float).reshape(-1, 2)
    length = np.linalg.norm(p1 - p0, axis=1)
    u = (p1 - p0) / np.maximum(length, 1e-9)[:, None]
    return p0, p1, length, u, np.column_stack((-u[:, 1], u[:, 0]))


@dataclass(frozen=True)
class Footprint:
    """A vehicle's oriented box on the ground: centre (x, y) [m], length/width [m] along/across
    ``yaw`` [rad], in ``frame``; confidence in [0, 1]."""

    center: tuple[float, float]
    length: float
    width: float
    yaw: float
    confidence: float = 1.0
    frame: str = "base_link"

    def corners(self) -> np.ndarray:
        """(4,2) corners [m], counter-clockwise (:func:`perception.geometry.box_corners`)."""
        return box_corners(self.center, self.yaw, self.length, self.width)
