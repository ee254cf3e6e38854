"""Vehicles from footprints accumulated over frames, and spot occupancy.

Footprints perception reports in ``base_link`` are moved into ``map`` with the robot pose and kept.
``VehicleTracker.vehicles()`` clusters their centres with DBSCAN (as the Remote Sens. 2021 paper
clusters its vehicle detections; centres pooled into small grid cells first) and fuses each cluster
into one oriented box: confidence-weighted mean centre, axial (π-periodic) mean heading, weighted
median length and width, and the number of detections. Then one car is one box: a box narrower than a
car is dropped, as is one lying mostly inside a larger, better-supported one (a fragment of that car)
or overlapping a better-supported one at all (another fit of it). :func:`drop_structure` takes out
what the LiDAR map shows to be walls, fences or buildings. ``occupancy`` marks a spot occupied when
one vehicle covers more than a threshold fraction of the spot's area.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from shapely import STRtree
from shapely.geometry import Polygon
from sklearn.cluster import DBSCAN

from perception.geometry import Pose2, box_corners, wrap_angle
from perception.types import Footprint


@dataclass(frozen=True)
class OccupancyConfig:
    """eps [m]: DBSCAN neighbourhood of footprint centres; min_samples: detections that make a vehicle;
    overlap_threshold: share of a spot's area a vehicle must cover to occupy it; min_confidence:
    footprints below it are ignored. The 0.2 default of overlap_threshold sits between the shares
    measured with the true footprints of generated lots (sim.world.lot, 30 % of vehicles over a line):
    occupied spots >= 0.34, empty ones <= 0.08. fragment_overlap: see :func:`drop_fragments` (1 keeps
    every box). min_width [m]: a fused box narrower than this is no car but a wall, fence or kerb seen
    edge-on (0.1–0.5 m). The narrowest car is about 1.5 m wide, but one seen from one side only, its far
    side hidden behind its near face, fuses to about 1.2 m, so the bound sits between the two kinds.
    max_overlap: parked cars do not overlap, so a box with more
    than this share of its area under a better-supported one is another view of that car
    (:func:`suppress_overlaps`; 1 keeps every box). piece_support: a box touching a box fused from at
    least 1 / piece_support times as many detections is a piece of that car (:func:`suppress_overlaps`;
    0 keeps every box). split_gap [m]: a cluster whose footprint centres fall in two groups at least this
    far apart across its box is two cars side by side (:func:`split_side_by_side`): the narrowest car's
    width, which two parked cars' centres are at least apart (0: no split)."""

    eps: float = 0.8
    min_samples: int = 3
    overlap_threshold: float = 0.2
    min_confidence: float = 0.0
    fragment_overlap: float = 0.5
    min_width: float = 0.8
    max_overlap: float = 0.15
    piece_support: float = 0.2
    split_gap: float = 1.5

    def __post_init__(self) -> None:
        if self.eps <= 0 or self.min_samples < 1 or not (0.0 < self.overlap_threshold < 1.0):
            raise ValueError(
                f"bad occupancy config: eps={self.eps}, min_samples={self.min_samples}, "
                f"overlap_threshold={self.overlap_threshold}"
            )
        if not self.split_gap >= 0.0:
            raise ValueError(f"bad occupancy config: split_gap={self.split_gap} (>= 0)")
        if not 0.0 <= self.piece_support < 1.0:
            raise ValueError(f"bad occupancy config: piece_support={self.piece_support} (0 <= it < 1)")


@dataclass(frozen=True)
class Vehicle:
    """A fused vehicle in ``map``: centre (x, y) [m], length/width [m], yaw [rad] (π-ambiguous),
    detections (footprints fused), confidence in [0, 1]."""

    center: tuple[float, float]
    length: float
    width: float
    yaw: float
    detections: int
    confidence: float

    def corners(self) -> np.ndarray:
        """(4,2) corners [m], counter-clockwise (:func:`perception.geometry.box_corners`)."""
        return box_corners(self.center, self.yaw, self.length, self.width)


def _weighted_median(x: np.ndarray, w: np.ndarray) -> float:
    k = np.argsort(x)
    c = np.cumsum(w[k])
    return float(x[k][np.searchsorted(c, 0.5 * c[-1])])


def fuse(rows: np.ndarray) -> Vehicle:
    """One box from (N,6) rows of x, y, length, width, yaw, confidence (length and width swapped per
    row where a detector reported them the other way round)."""
    rows = np.array(rows, dtype=float)
    swap = rows[:, 3] > rows[:, 2]
    rows[swap, 2], rows[swap, 3] = rows[swap, 3], rows[swap, 2].copy()
    rows[swap, 4] += np.pi / 2
    w = np.maximum(rows[:, 5], 1e-6)
    cx, cy = np.average(rows[:, 0], weights=w), np.average(rows[:, 1], weights=w)
    yaw = 0.5 * np.arctan2(np.sum(w * np.sin(2 * rows[:, 4])), np.sum(w * np.cos(2 * rows[:, 4])))
    length, width = _weighted_median(rows[:, 2], w), _weighted_median(rows[:, 3], w)
    conf = float(1.0 - np.prod(1.0 - np.clip(rows[:, 5], 0.0, 0.999)))  # at least one detection right
    return Vehicle(
        (float(cx), float(cy)), float(length), float(width), float(wrap_angle(yaw)), len(rows), conf
    )


class VehicleTracker:
    """Footprints accumulated over frames in ``map``; ``vehicles()`` clusters them.

    DBSCAN runs on footprint centres pooled into ``cell`` [m] grid cells (cell centroids weighted by
    their number of footprints, so the cost follows the area seen, not the number of frames); the
    footprints of each cluster's cells are then fused. The result is cached until the next ``add``.
    """

    def __init__(self, config: OccupancyConfig | None = None, cell: float = 0.2) -> None:
        self.config = config or OccupancyConfig()
        self.cell = float(cell)
        self._rows: list[np.ndarray] = []
        self._cache: list[Vehicle] | None = None
        self._boxes: list[Vehicle] | None = None

    def __len__(self) -> int:
        return sum(len(r) for r in self._rows)

    def add(self, footprints: Sequence[Footprint], pose: Pose2) -> None:
        """Store ``footprints`` (``base_link``, or already ``map``) seen from ``pose`` (base_link in map)."""
        rows = []
        for f in footprints:
            if f.confidence < self.config.min_confidence:
                continue
            if f.frame == "map":
                c, yaw = np.asarray(f.center, float), f.yaw
            elif f.frame == "base_link":
                c, yaw = pose.transform_points(np.asarray(f.center, float))[0], pose.yaw + f.yaw
            else:
                raise ValueError(f"footprint frame {f.frame!r} is neither 'base_link' nor 'map'")
            rows.append([c[0], c[1], f.length, f.width, wrap_angle(yaw), f.confidence])
        if rows:
            self._rows.append(np.asarray(rows, dtype=float))
            self._cache = self._boxes = None

    def boxes(self) -> list[Vehicle]:
        """DBSCAN on the footprint centres; one fused box per cluster (noise points dropped), less the
        fragments of larger boxes: everything the cameras saw standing on the lot, a car seen from one
        side only (narrower than it is) included. What hides the paint from the cameras is these."""
        if self._boxes is not None:
            return list(self._boxes)
        if not self._rows:
            return []
        self._rows = [np.vstack(self._rows)]
        rows = self._rows[0]
        keys = np.floor(rows[:, :2] / self.cell).astype(np.int64)
        keys = (keys[:, 0] << 32) + (keys[:, 1] & 0xFFFFFFFF)
        _, inv, counts = np.unique(keys, return_inverse=True, return_counts=True)
        inv = inv.reshape(-1)
        cx = np.bincount(inv, weights=rows[:, 0]) / counts
        cy = np.bincount(inv, weights=rows[:, 1]) / counts
        cell_labels = DBSCAN(eps=self.config.eps, min_samples=self.config.min_samples).fit_predict(
            np.column_stack((cx, cy)), sample_weight=counts
        )
        labels = cell_labels[inv]
        cfg = self.config
        out = [
            v
            for k in sorted(set(cell_labels.tolist()) - {-1})
            for v in split_side_by_side(rows[labels == k], cfg.split_gap, cfg.min_samples)
        ]
        self._boxes = sorted(drop_fragments(out, self.config.fragment_overlap), key=lambda v: v.center)
        return list(self._boxes)

    def vehicles(self) -> list[Vehicle]:
        """The cars among :meth:`boxes`: one box per car (boxes narrower than a car dropped, pieces of a
        car and overlapping fits of one car suppressed)."""
        if self._cache is not None:
            return list(self._cache)
        cfg = self.config
        out = [v for v in self.boxes() if v.width >= cfg.min_width]
        kept = suppress_overlaps(out, cfg.max_overlap, cfg.piece_support)
        self._cache = sorted(kept, key=lambda v: v.center)
        return list(self._cache)


def split_side_by_side(rows: np.ndarray, gap: float, min_rows: int = 3) -> list[Vehicle]:
    """The footprint rows (N,6) of one DBSCAN cluster fused into one box per car: split in two (and each
    part again) where their centres, across the cluster's fused box, fall in two groups whose means are
    at least ``gap`` [m] apart and whose spread is less than half that distance (within-group squared
    deviations under half the total), each of at least ``min_rows`` rows. Partial views of two cars side
    by side can chain their centres into one cluster; their complete views still centre on each car.
    ``gap`` 0 keeps the cluster whole."""
    v = fuse(rows)
    if gap <= 0.0 or len(rows) < 2 * min_rows:
        return [v]
    across = np.array([-np.sin(v.yaw), np.cos(v.yaw)])
    t = (rows[:, :2] - np.asarray(v.center)) @ across
    order = np.argsort(t, kind="stable")
    ts = t[order]
    n = len(ts)
    k = np.arange(min_rows, n - min_rows + 1)  # the first group is ts[:k]
    c1, c2 = np.cumsum(ts), np.cumsum(ts**2)
    s1, q1 = c1[k - 1], c2[k - 1]
    s2, q2 = c1[-1] - s1, c2[-1] - q1
    within = (q1 - s1**2 / k) + (q2 - s2**2 / (n - k))
    best = int(np.argmin(within))
    kb = int(k[best])
    total = c2[-1] - c1[-1] ** 2 / n
    sep = s2[best] / (n - kb) - s1[best] / kb
    if not (sep >= gap and within[best] < 0.5 * total):
        return [v]
    a, b = rows[order[:kb]], rows[order[kb:]]
    return [*split_side_by_side(a, gap, min_rows), *split_side_by_side(b, gap, min_rows)]


def drop_fragments(vehicles: Sequence[Vehicle], overlap: float = 0.5) -> list[Vehicle]:
    """Drop a vehicle box that lies ``overlap`` or more of its area inside a larger box with at least as
    many detections: a fragment of that car (its bonnet or a side, seen alone from some views, whose
    centres DBSCAN kept apart), not a car of its own. ``overlap`` ≥ 1 keeps every box."""
    if overlap >= 1.0 or len(vehicles) < 2:
        return list(vehicles)
    polys = [Polygon(v.corners()) for v in vehicles]
    tree = STRtree(polys)
    keep = []
    for i, (v, p) in enumerate(zip(vehicles, polys)):
        inside = False
        for j in tree.query(p):
            j = int(j)
            q = polys[j]
            if (
                j != i
                and q.area > p.area
                and vehicles[j].detections >= v.detections
                and p.intersection(q).area >= overlap * p.area
            ):
                inside = True
                break
        if not inside:
            keep.append(v)
    return keep


def suppress_overlaps(
    vehicles: Sequence[Vehicle], max_overlap: float = 0.15, piece_support: float = 0.0
) -> list[Vehicle]:
    """One car, one box: boxes taken best-supported first (most detections, then confidence), each
    dropped when more than ``max_overlap`` of its area lies under the boxes kept before it, or when it
    touches a kept box fused from at least ``1 / piece_support`` times as many detections. Parked cars
    do not overlap; two boxes that do are two fits of one car (from partial views completed along
    different axes), and the one fused from more views is kept. Nor do they touch, and a car beside a
    well-seen one is passed as closely and for as long, so it is seen in a comparable number of frames:
    a box touching one seen far more often is a piece of that car (a bonnet or a flank seen alone from a
    few views, outside the box the other views fused). ``max_overlap`` ≥ 1 keeps overlapping boxes,
    ``piece_support`` 0 keeps pieces."""
    if len(vehicles) < 2 or (max_overlap >= 1.0 and piece_support <= 0.0):
        return list(vehicles)
    order = sorted(range(len(vehicles)), key=lambda i: (-vehicles[i].detections, -vehicles[i].confidence))
    polys = [Polygon(v.corners()) for v in vehicles]
    kept: list[int] = []
    for i in order:
        p = polys[i]
        if p.area <= 0:
            continue
        touching = [j for j in kept if p.intersects(polys[j])]
        if any(piece_support * vehicles[j].detections >= vehicles[i].detections for j in touching):
            continue
        covered = sum(p.intersection(polys[j]).area for j in touching)
        if max_overlap >= 1.0 or covered <= max_overlap * p.area:
            kept.append(i)
    return [vehicles[i] for i in sorted(kept)]


@dataclass(frozen=True)
class StructureConfig:
    """Structure in the horizontal LiDAR's map (:func:`structure_points`). cell / gap [m]: the points are
    grouped as connected components of a ``cell`` grid with gaps up to ``gap`` bridged; a group is
    structure when it runs on longer than any car (``min_length``) and is a wall's line (thinner than
    ``wall_width`` across) or spreads beyond a car's width the other way too (``min_spread``: a
    building's corner). ``share``: a vehicle box is structure when more than this share of the LiDAR
    points in it (grown by ``margin``) are structure; ``min_points``: fewer say nothing."""

    cell: float = 0.1
    gap: float = 0.3
    min_length: float = 7.5
    wall_width: float = 0.5
    min_spread: float = 4.0
    share: float = 0.5
    margin: float = 0.3
    min_points: int = 10


def structure_points(points: np.ndarray, config: StructureConfig = StructureConfig()) -> np.ndarray:
    """(N,) bool: which of the LiDAR map's points (N,2) [m] are static structure (walls, fences, the faces
    of buildings), not cars: groups longer than any car that are a wall's thin line or a building's
    corner. A row of cars parked side by side is as long, but its faces stand at different depths and
    its gaps split it."""
    from perception.vehicles import VehicleConfig, cluster_points

    xy = np.asarray(points, float).reshape(-1, 2)
    out = np.zeros(len(xy), dtype=bool)
    if len(xy) == 0:
        return out
    c = config
    for g in cluster_points(xy, VehicleConfig(cell=c.cell, gap=c.gap)):
        if len(g) < 3:
            continue
        q = xy[g] - xy[g].mean(axis=0)
        _, _, vt = np.linalg.svd(q, full_matrices=False)
        t = q @ vt.T
        length, spread = np.ptp(t[:, 0]), np.ptp(t[:, 1])
        thin = np.percentile(np.abs(t[:, 1]), 95) * 2 <= c.wall_width
        if length >= c.min_length and (thin or spread >= c.min_spread):
            out[g] = True
    return out


def drop_structure(
    vehicles: Sequence[Vehicle], points: np.ndarray, config: StructureConfig = StructureConfig()
) -> list[Vehicle]:
    """The vehicles less those that are static structure in the LiDAR map (``points`` (N,2) [m], the
    SLAM map's scans): a wall, a fence or a building's face that the cameras' depth took for a car's
    side (:func:`structure_points`)."""
    xy = np.asarray(points, float).reshape(-1, 2)
    if len(xy) == 0 or not vehicles:
        return list(vehicles)
    from scipy.spatial import cKDTree

    wall = structure_points(xy, config)
    if not wall.any():
        return list(vehicles)
    tree = cKDTree(xy)
    keep = []
    for v in vehicles:
        p = Polygon(v.corners()).buffer(config.margin)
        r = 0.5 * float(np.hypot(v.length, v.width)) + config.margin
        idx = np.array(tree.query_ball_point(v.center, r), dtype=int)
        if len(idx):
            from shapely import contains_xy

            idx = idx[contains_xy(p, xy[idx, 0], xy[idx, 1])]
        if len(idx) >= config.min_points and wall[idx].mean() > config.share:
            continue
        keep.append(v)
    return keep


def _polygon(spot) -> Polygon:
    return Polygon(np.asarray(getattr(spot, "polygon", spot), dtype=float).reshape(-1, 2))


def overlap_fractions(spots: Sequence, vehicles: Sequence[Vehicle]) -> list[tuple[float, int]]:
    """Per spot: the largest share of its area one vehicle covers, and that vehicle's index (-1: none)."""
    vp = [Polygon(v.corners()) for v in vehicles]
    tree = STRtree(vp) if vp else None
    out = []
    for s in spots:
        g = _polygon(s)
        best, bi = 0.0, -1
        if tree is not None and g.area > 0:
            for k in tree.query(g):
                f = g.intersection(vp[int(k)]).area / g.area
                if f > best:
                    best, bi = f, int(k)
        out.append((float(best), bi))
    return out


def occupancy(
    spots: Sequence, vehicles: Sequence[Vehicle], overlap_threshold: float = 0.2
) -> list[tuple[bool, float]]:
    """Per spot (a ``Spot`` or a (4,2) polygon [m]): (occupied, confidence in [0, 1]).

    Occupied when one vehicle covers more than ``overlap_threshold`` of the spot's area. Confidence
    grows with the distance of the covered share from the threshold (full at 0.2 away) and, for
    occupied spots, with the vehicle's confidence.
    """
    out = []
    for f, k in overlap_fractions(spots, vehicles):
        occ = f > overlap_threshold
        margin = min(1.0, abs(f - overlap_threshold) / 0.2)
        conf = 0.5 + 0.5 * margin
        if occ:
            conf = 0.5 + (conf - 0.5) * vehicles[k].confidence
        out.append((bool(occ), float(conf)))
    return out
