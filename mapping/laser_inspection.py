"""Laser inspection (Wanayuth et al.): the vertical LRF's returns accumulated in ``map``.

Each LRF scan is split by height (:func:`perception.guidelines.split_scan`: ground below
``height_threshold``, objects above) and moved into ``map`` with the estimated pose. Object points are
kept on a 3D voxel grid (one point per ``voxel`` cell, the first seen), ground returns on a 2D grid (so
that "the LRF looked here and saw asphalt" is known). From them:

* :meth:`LrfInspector.points_in` — the object points of a spot: inside its polygon (shrunk across,
  extended ``overhang`` out of the entrance, as the paper collects points from before the band start):
  that spot's vehicle as the laser saw it (the points between the guidelines that bound the spot, in
  the paper's words; here the bounds are the mapped spot's separators);
* :meth:`LrfInspector.occupancy` — laser-only occupancy: a spot is occupied when at least
  ``min_points`` vehicle points lie inside it, unknown when the laser saw neither objects nor ground
  there (confidence 0). A vehicle point is an object point at a vehicle's height (at least
  ``vehicle_min_height``: kerbs, islands and wheel stops, 0.10–0.20 m, are lower than any car's body),
  and the points must have a vehicle's shape as the laser sees it from the aisle: spread across the
  stall (``min_width``), not a sliver along one side (a neighbour's flank), with their near face in the
  front part of the stall (``max_setback``), not along its back (a wall, fence or kerb behind it).

* :meth:`LrfInspector.marking_segments` — the guideline map (laser-only markings): ground returns at
  paint height feed an asphalt intensity-vs-range curve learnt online
  (:class:`perception.guidelines.IntensityCurve`); those far enough above it are paint, and their
  points in ``map`` become line segments (:func:`perception.guidelines.paint_lines`). The spot detector
  on them gives laser-only spots (the ``lrf`` occupancy mode). Memory stays bounded: only returns
  above a looser bound are kept (4 % of the ground returns on the generated lots).

Points farther than ``max_lateral`` from the robot or higher than ``max_height`` (trees, buildings) are
dropped at the source.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from perception.geometry import Pose2
from perception.guidelines import GuidelineConfig, IntensityCurve, PaintMapConfig, paint_lines, split_scan


@dataclass(frozen=True)
class InspectionConfig:
    height_threshold: float = 0.15  # [m] ground / object split (base_link z)
    max_height: float = 2.5  # [m] object points above are structure, not vehicles
    max_lateral: float = 9.0  # [m] from the robot, across the path
    voxel: float = 0.04  # [m] object point grid
    ground_cell: float = 0.25  # [m] ground coverage grid
    min_points: int = 25  # object points in a spot for "occupied"
    min_ground: int = 4  # ground cells in a spot for "seen empty"
    shrink: float = 0.3  # [m] spot polygon shrunk by this before counting: a neighbour parked up to
    # 0.3 m over the line is not this spot's vehicle
    overhang: float = 0.9  # [m] and extended this far out of its entrance (the face the laser sees)
    min_width: float = 0.8  # [m] the object points must spread this wide along the entrance: a vehicle's
    # face, not the side of a neighbour parked over the line
    vehicle_min_height: float = 0.3  # [m] object points below are kerbs, islands, wheel stops (0.1–0.2 m)
    max_setback: float = 0.6  # the vehicle's near face lies within this share of the stall's depth from
    # its entrance (a compact car deep in a long stall: ~0.35); points only along the back are structure
    seen_share: float = 0.5  # share of a spot's ground cells seen for full confidence that it is empty
    paint: PaintMapConfig = PaintMapConfig()  # the guideline map (laser-only markings and spots)
    refit_every: int = 100  # scans between refits of the asphalt intensity curve while driving


class LrfInspector:
    """Accumulates vertical-LRF scans at the estimated pose; answers per-spot questions."""

    def __init__(self, cfg: InspectionConfig = InspectionConfig()) -> None:
        self.cfg = cfg
        self._params = GuidelineConfig(height_threshold=cfg.height_threshold)
        self._voxels: dict[tuple[int, int, int], tuple[float, float, float]] = {}
        self._ground: set[tuple[int, int]] = set()
        self.scans = 0
        self._cache: np.ndarray | None = None
        self.curve = IntensityCurve()
        self._paint: list[
            np.ndarray
        ] = []  # (K,4) float32 candidate paint returns: x, y [m, map], range, intensity
        self._markings: list | None = None

    @classmethod
    def from_points(
        cls,
        object_points: np.ndarray,
        ground_cells: np.ndarray,
        cfg: InspectionConfig = InspectionConfig(),
        markings: np.ndarray | None = None,
    ) -> LrfInspector:
        """An inspector holding already accumulated object points (N,3) and ground cell centres (M,2) [m],
        and the guideline map's segments as (K,5) rows x0, y0, x1, y1, width [m] (:meth:`markings_array`)."""
        ins = cls(cfg)
        if markings is not None:
            from perception.types import LineSegment

            ins._markings = [
                LineSegment((float(m[0]), float(m[1])), (float(m[2]), float(m[3])), float(m[4]), 1, "map")
                for m in np.asarray(markings, float).reshape(-1, 5)
            ]
        pts = np.asarray(object_points, float).reshape(-1, 3)
        ins._voxels = {tuple(k): tuple(p) for k, p in zip(np.floor(pts / cfg.voxel).astype(np.int64), pts)}
        ins._ground = {
            tuple(k)
            for k in np.floor(np.asarray(ground_cells, float).reshape(-1, 2) / cfg.ground_cell).astype(
                np.int64
            )
        }
        return ins

    def add(self, scan, pose: Pose2) -> None:
        """One ``robot.hal.LaserScan`` of the vertical LRF with ``base_link`` at ``pose`` in ``map``."""
        sp = split_scan(
            scan.ranges,
            scan.angles,
            scan.mount,
            scan.intensities,
            self._params,
            scan.range_min,
            scan.range_max,
        )
        pts = sp.points
        keep = (np.abs(pts[:, 1]) <= self.cfg.max_lateral) & (pts[:, 2] <= self.cfg.max_height)
        pts, ground = pts[keep], sp.ground[keep]
        if len(pts) == 0:
            return
        xy = pose.transform_points(pts[:, :2])
        obj = np.column_stack((xy[~ground], pts[~ground, 2]))
        if len(obj):
            keys = np.floor(obj / self.cfg.voxel).astype(np.int64)
            for key, p in zip(map(tuple, keys.tolist()), map(tuple, obj.tolist())):  # Python ints, floats
                self._voxels.setdefault(key, p)
            self._cache = None
        g = np.floor(xy[ground] / self.cfg.ground_cell).astype(np.int64)
        self._ground.update(map(tuple, g.tolist()))
        self._add_paint(xy, pts[:, 2], sp.ranges[keep], sp.intensities[keep], ground)
        self.scans += 1

    def _add_paint(self, xy, z, ranges, intensities, ground) -> None:
        """Ground returns at paint height into the intensity curve; those that may be paint (above the
        curve by ``candidate_sigma``, or all while it is learnt) kept for :meth:`marking_segments`."""
        p = self.cfg.paint
        flat = ground & (np.abs(z) <= p.max_z) & np.isfinite(intensities)
        if not flat.any():
            return
        r, i = ranges[flat], intensities[flat]
        self.curve.add(r, i)
        if self.curve.count < p.warmup:
            cand = np.ones(len(r), bool)
        else:
            res = self.curve.residual(r, i, refresh=self.scans % self.cfg.refit_every == 0)
            cand = ~(res <= p.candidate_sigma)  # NaN (a range the curve has not seen yet) is kept
        if cand.any():
            self._paint.append(np.column_stack((xy[flat][cand], r[cand], i[cand])).astype(np.float32))
            self._markings = None

    def paint_points(self) -> np.ndarray:
        """(N,2) [m] the returns classified as paint with the final intensity curve."""
        if not self._paint:
            return np.zeros((0, 2))
        c = np.vstack(self._paint)
        self._paint = [c]
        res = self.curve.residual(c[:, 2], c[:, 3], refresh=True)
        return c[res > self.cfg.paint.paint_sigma, :2].astype(np.float64)

    def markings_array(self) -> np.ndarray:
        """(K,5) [m] the guideline map's segments: x0, y0, x1, y1, width."""
        return np.array([[*s.p0, *s.p1, s.width] for s in self.marking_segments()], float).reshape(-1, 5)

    def marking_segments(self) -> list:
        """The guideline map: line segments (frame ``map``) through the paint returns
        (:func:`perception.guidelines.paint_lines`); laser-only markings, from which
        ``mapping.spots.detect_spots`` finds laser-only spots."""
        if self._markings is None:
            self._markings = paint_lines(self.paint_points(), self.cfg.paint)
        return list(self._markings)

    def object_points(self) -> np.ndarray:
        """(N,3) [m] object points in ``map`` (one per voxel)."""
        if self._cache is None:
            self._cache = np.array(list(self._voxels.values()), float).reshape(-1, 3)
        return self._cache

    def ground_cells(self) -> np.ndarray:
        """(M,2) [m] centres of the ground cells the laser saw."""
        g = np.array(sorted(self._ground), float).reshape(-1, 2)
        return (g + 0.5) * self.cfg.ground_cell

    def region(self, polygon: np.ndarray, entrance: np.ndarray | None = None):
        """The shapely area whose object points belong to a spot: the polygon extended ``overhang`` out of
        its ``entrance`` (2,2) (vehicles stick out; the laser sees their aisle-side face), shrunk by
        ``shrink`` (the neighbours' sides)."""
        from shapely.geometry import Polygon

        poly = Polygon(polygon)
        if entrance is not None:
            e = np.asarray(entrance, float)
            u = e[1] - e[0]
            n = np.array([-u[1], u[0]]) / max(float(np.linalg.norm(u)), 1e-9)
            if (e.mean(axis=0) - np.asarray(polygon).mean(axis=0)) @ n < 0:
                n = -n
            poly = poly.union(
                Polygon([e[0], e[1], e[1] + self.cfg.overhang * n, e[0] + self.cfg.overhang * n])
            )
        return poly.buffer(-self.cfg.shrink)

    def points_in(
        self, polygon: np.ndarray, pts: np.ndarray | None = None, entrance: np.ndarray | None = None
    ) -> np.ndarray:
        """Object points (K,3) of the spot ``polygon`` (4,2) [m, map] (see :meth:`region`)."""
        from shapely import contains_xy

        pts = self.object_points() if pts is None else pts
        if len(pts) == 0:
            return pts
        shape = self.region(polygon, entrance)
        if shape.is_empty:
            return pts[:0]
        x0, y0, x1, y1 = shape.bounds
        near = (pts[:, 0] >= x0) & (pts[:, 0] <= x1) & (pts[:, 1] >= y0) & (pts[:, 1] <= y1)
        cand = pts[near]
        return cand[contains_xy(shape, cand[:, 0], cand[:, 1])]

    def vehicle_points(self) -> np.ndarray:
        """(N,3) [m] the object points at a vehicle's height (``vehicle_min_height`` and up)."""
        pts = self.object_points()
        return pts[pts[:, 2] >= self.cfg.vehicle_min_height]

    def _vehicle_shaped(self, inside: np.ndarray, polygon: np.ndarray, ent: np.ndarray) -> bool:
        """Do a spot's vehicle points look like a vehicle seen from its entrance: spread across the stall
        (not a neighbour's flank along one side) and with their near face in its front part (not only
        along its back: a wall, fence or kerb behind it)?"""
        u = ent[1] - ent[0]
        u = u / max(float(np.linalg.norm(u)), 1e-9)
        t = inside[:, :2] @ u
        if np.percentile(t, 95) - np.percentile(t, 5) < self.cfg.min_width:
            return False
        n = np.array([-u[1], u[0]])
        poly = np.asarray(polygon, float)
        if (poly.mean(axis=0) - ent.mean(axis=0)) @ n < 0:
            n = -n  # into the stall
        depth = float(((poly - ent[0]) @ n).max())
        near = float(np.percentile((inside[:, :2] - ent[0]) @ n, 10))
        return near <= self.cfg.max_setback * depth

    def occupancy(self, polygons, entrances=None) -> list[tuple[bool | None, float]]:
        """Per polygon (occupied, confidence); (None, 0.0) when the laser saw nothing there. Ground
        coverage counts inside the polygon itself (shrunk): the more of it the laser saw, the surer an
        empty spot is."""
        from shapely import contains_xy
        from shapely.geometry import Polygon

        pts = self.vehicle_points()
        ground = self.ground_cells()
        cell = self.cfg.ground_cell**2
        out = []
        for i, poly in enumerate(polygons):
            ent = None if entrances is None else np.asarray(entrances[i], float)
            inside = self.points_in(poly, pts, ent)
            n = len(inside)
            if n >= self.cfg.min_points and ent is not None and not self._vehicle_shaped(inside, poly, ent):
                n = 0
            shape = Polygon(poly).buffer(-self.cfg.shrink)
            ng = (
                int(contains_xy(shape, ground[:, 0], ground[:, 1]).sum())
                if len(ground) and not shape.is_empty
                else 0
            )
            if n >= self.cfg.min_points:
                out.append((True, float(min(1.0, 0.5 + 0.5 * n / (4 * self.cfg.min_points)))))
            elif ng >= self.cfg.min_ground:
                seen = min(1.0, ng * cell / max(shape.area, 1e-9) / self.cfg.seen_share)
                out.append((False, float(0.5 + 0.5 * seen * (1 - n / self.cfg.min_points))))
            else:
                out.append((None, 0.0))
        return out


FUSE_CLIP = 0.95
"""no single source is surer than this that a spot is occupied (or empty) when the two are fused"""


def _logit(occupied: bool, conf: float) -> float:
    p = float(np.clip(conf if occupied else 1.0 - conf, 1.0 - FUSE_CLIP, FUSE_CLIP))
    return float(np.log(p / (1.0 - p)))


def fuse(
    camera: list[tuple[bool, float]], laser: list[tuple[bool | None, float]]
) -> list[tuple[bool, float]]:
    """Fused occupancy, each source weighed by its evidence: the log-odds of "occupied" add up, each
    source's (occupied, confidence) read as the probability conf (occupied) or 1 − conf (empty), clipped
    to [1 − FUSE_CLIP, FUSE_CLIP]. Agreeing sources raise the confidence; where they disagree the surer
    one decides (a vehicle box barely over the spot loses to many laser points of a car's face, a
    laser that saw a few points loses to a car mapped over the whole spot); an even split goes to the
    laser, which measures the vehicle directly. A spot the laser did not see keeps the camera's answer."""
    out = []
    for (c_occ, c_conf), (l_occ, l_conf) in zip(camera, laser):
        if l_occ is None:
            out.append((bool(c_occ), float(c_conf)))
            continue
        z = _logit(c_occ, c_conf) + _logit(l_occ, l_conf)
        occ = z > 1e-9 or (abs(z) <= 1e-9 and bool(l_occ))
        out.append((bool(occ), float(1.0 / (1.0 + np.exp(-abs(z))))))
    return out


def laser_only(laser: list[tuple[bool | None, float]]) -> list[tuple[bool, float]]:
    """Laser occupancy with unseen spots reported empty at confidence 0."""
    return [(bool(o), float(c)) if o is not None else (False, 0.0) for o, c in laser]
