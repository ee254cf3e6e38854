"""Laser guideline extraction from a vertical-plane LRF (Wanayuth, Ohya, Tsubouchi).

The LRF scans a plane perpendicular to the ground and to the driving direction (``base_link`` y–z
plane). The method, one function per step:

1. :func:`split_scan` — beams → 3D points in ``base_link``; a height threshold ``H_threshold`` splits
   them into *ground* and *object* points.
2. :func:`fit_intensity_line` — a straight line ``intensity = a·range + b`` through the asphalt
   returns (robust fit: paint is the upper outlier); ground points whose intensity lies above the line
   plus a margin are *guideline* points (:func:`guideline_mask`).
3. :func:`accumulate` — scans and their poses (``base_link`` in a path frame whose x runs along the
   drive, as in the paper) stack into one labelled cloud.
4. :func:`detect_guidelines` — guideline points within the range ``V`` beyond the nearest guideline
   point of each side are kept (this drops the far end line that would join the dividers) and grouped
   into separate guidelines by connected components on a grid.
5. :func:`pair_guidelines` — neighbouring guidelines of one side whose spacing is a plausible spot
   width bound one spot.
6. :func:`spot_vehicle_points` — object points between a pair of guidelines are that spot's vehicle.

Inputs are plain arrays (ranges, angles, intensities) and a :class:`perception.geometry.Mount`;
beams are in the sensor body x–y plane at ``angle`` about body z (``robot.hal.LaserScan`` layout).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import cv2
import numpy as np

from perception.geometry import Mount, Pose2

GROUND, GUIDELINE, OBJECT = 0, 1, 2  # point labels in an accumulated cloud


@dataclass(frozen=True)
class GuidelineConfig:
    """Parameters of the method (lengths [m]).

    height_threshold: points below it (``base_link`` z) are ground, above it objects (H_threshold).
    intensity_line: a fixed separating line (a, b) with intensity = a·range + b (the paper sets it by
        two points, experimentally); None fits the asphalt line to the data.
    intensity_margin_sigma / intensity_margin_min: the fitted line is raised by
        max(k·σ_asphalt, min) to separate paint from asphalt.
    band: V, the range kept beyond the nearest guideline point of each side (paper: 2 m).
    cell: grid cell of the connected-component grouping; gap: largest gap bridged inside one line.
    min_points / min_length: smaller groups are dropped (far, low-quality guideline data).
    max_tilt_deg: a guideline must run across the path (within this angle of the path-frame y axis;
        45° angled stalls pass): drops the bottom edge of a vehicle's near face, which lies below the
        height threshold and can be brighter than asphalt.
    spot_width: (min, max) spacing of two guidelines that bound one spot.
    spot_depth: how far beyond the band start a spot's vehicle points are collected (less than the
        stall length, so the back curb and the next row stay out); aisle_overhang: how far towards the
        robot (vehicles sticking out of their spot).
    vehicle_min_height: object points lower than this (curbs, wheel stops) are not vehicle points;
    min_vehicle_points: a spot with fewer vehicle points is empty.
    """

    height_threshold: float = 0.10
    intensity_line: tuple[float, float] | None = None
    intensity_margin_sigma: float = 4.0
    intensity_margin_min: float = 0.05
    band: float = 2.0
    band_start_quantile: float = 0.02
    cell: float = 0.05
    gap: float = 0.15
    min_points: int = 8
    min_length: float = 0.5
    max_tilt_deg: float = 50.0
    spot_width: tuple[float, float] = (1.8, 4.0)
    spot_depth: float = 5.0
    aisle_overhang: float = 1.0
    vehicle_min_height: float = 0.3
    min_vehicle_points: int = 30


@dataclass(frozen=True)
class ScanSplit:
    """One scan split by height: ``points`` (N,3) [m] in ``base_link``, ``ranges`` (N,) [m],
    ``intensities`` (N,), ``ground`` (N,) bool (the rest are object points). Invalid beams are dropped."""

    points: np.ndarray
    ranges: np.ndarray
    intensities: np.ndarray
    ground: np.ndarray


@dataclass(frozen=True)
class LrfCloud:
    """Scans stacked in the path frame: ``points`` (N,3) [m]; ``labels`` (N,) GROUND/GUIDELINE/OBJECT;
    ``lateral`` (N,) [m] the point's ``base_link`` y at scan time (its side and distance from the
    robot's path); ``ranges`` (N,) [m]; ``intensities`` (N,)."""

    points: np.ndarray
    labels: np.ndarray
    lateral: np.ndarray
    ranges: np.ndarray
    intensities: np.ndarray


@dataclass(frozen=True)
class Guideline:
    """One painted line seen by the LRF, in the path frame: ``p0``/``p1`` endpoints (x, y) [m] (p0
    nearer the robot's path), ``centroid`` (x, y) [m], ``side`` +1 left / -1 right of the path,
    ``support`` = number of guideline points."""

    p0: tuple[float, float]
    p1: tuple[float, float]
    centroid: tuple[float, float]
    side: int
    support: int

    @property
    def length(self) -> float:
        return float(np.hypot(self.p1[0] - self.p0[0], self.p1[1] - self.p0[1]))

    def x_at(self, y: np.ndarray) -> np.ndarray:
        """Path-frame x [m] of the guideline (extended as a straight line) at lateral y [m]."""
        dx, dy = self.p1[0] - self.p0[0], self.p1[1] - self.p0[1]
        y = np.asarray(y, dtype=float)
        if abs(dy) < 1e-9:
            return np.full_like(y, self.centroid[0])
        return self.centroid[0] + (y - self.centroid[1]) * dx / dy


@dataclass(frozen=True)
class SpotBounds:
    """A spot bounded by two guidelines of one side: ``lower`` has the smaller path x."""

    lower: Guideline
    upper: Guideline
    side: int
    band_start: float  # [m] |lateral| where this side's guidelines begin

    @property
    def width(self) -> float:
        return float(self.upper.centroid[0] - self.lower.centroid[0])


@dataclass(frozen=True)
class SpotScan:
    """A spot's bounds, the object (vehicle) points found between them (path frame, (M,3) [m]) and
    whether there are enough of them for the spot to be occupied."""

    bounds: SpotBounds
    vehicle_points: np.ndarray = field(repr=False)
    occupied: bool = False


def split_scan(
    ranges: np.ndarray,
    angles: np.ndarray,
    mount: Mount,
    intensities: np.ndarray | None = None,
    params: GuidelineConfig = GuidelineConfig(),
    range_min: float = 0.0,
    range_max: float = np.inf,
) -> ScanSplit:
    """Step 1: beams [m], [rad] (sensor body x–y plane) → ``base_link`` points, split by height.

    NaN, non-finite and out-of-range beams are dropped; missing intensities become NaN.
    """
    r = np.asarray(ranges, dtype=float).ravel()
    a = np.asarray(angles, dtype=float).ravel()
    if a.shape != r.shape:
        raise ValueError(f"ranges and angles differ in length: {r.shape} vs {a.shape}")
    inten = np.full_like(r, np.nan) if intensities is None else np.asarray(intensities, dtype=float).ravel()
    if inten.shape != r.shape:
        raise ValueError(f"ranges and intensities differ in length: {r.shape} vs {inten.shape}")
    ok = np.isfinite(r) & (r >= range_min) & (r <= range_max) & (r > 0.0)
    r, a, inten = r[ok], a[ok], inten[ok]
    body = np.column_stack((r * np.cos(a), r * np.sin(a), np.zeros_like(r)))
    pts = body @ mount.rotation.T + mount.translation
    return ScanSplit(pts, r, inten, pts[:, 2] < params.height_threshold)


def fit_intensity_line(
    ranges: np.ndarray, intensities: np.ndarray, iterations: int = 5
) -> tuple[float, float, float]:
    """Step 2: robust straight line intensity = a·range + b through the asphalt returns.

    Paint is the bright minority, so the start is a line through per-range-bin medians (asphalt in every
    bin where paint is under half the returns) and the spread σ comes from the residuals *below* the
    line (asphalt only); then the line is refitted by least squares on the returns within 3σ.
    Returns (a, b, σ) with σ the spread [intensity units] of asphalt about the line.
    """
    r = np.asarray(ranges, dtype=float).ravel()
    i = np.asarray(intensities, dtype=float).ravel()
    ok = np.isfinite(r) & np.isfinite(i)
    r, i = r[ok], i[ok]
    if len(r) < 2:
        raise ValueError(f"need at least 2 ground points with intensity to fit the line, got {len(r)}")
    edges = np.unique(np.quantile(r, np.linspace(0.0, 1.0, min(12, len(r) // 5 + 2))))
    if len(edges) >= 3:
        b_idx = np.clip(np.searchsorted(edges, r, side="right") - 1, 0, len(edges) - 2)
        bins = [k for k in range(len(edges) - 1) if np.any(b_idx == k)]
        rm = np.array([np.median(r[b_idx == k]) for k in bins])
        im = np.array([np.median(i[b_idx == k]) for k in bins])
        a, b = np.polyfit(rm, im, 1) if np.ptp(rm) > 1e-6 else (0.0, float(np.median(i)))
    else:
        a, b = 0.0, float(np.median(i))
    sigma = 0.0
    for _ in range(iterations):
        res = i - (a * r + b)
        below = res[res <= 0.0]
        sigma = float(np.sqrt(np.mean(below**2))) if len(below) else 0.0
        sigma = max(sigma, 1e-9)
        keep = np.abs(res) <= 3.0 * sigma
        if keep.sum() < 2:
            break
        if np.ptp(r[keep]) > 1e-6:
            a, b = np.polyfit(r[keep], i[keep], 1)
        else:
            a, b = 0.0, float(np.mean(i[keep]))
    return float(a), float(b), float(sigma)


def guideline_mask(
    ranges: np.ndarray, intensities: np.ndarray, params: GuidelineConfig = GuidelineConfig()
) -> np.ndarray:
    """Step 2: which ground returns are paint (intensity above the separating line)."""
    r = np.asarray(ranges, dtype=float)
    i = np.asarray(intensities, dtype=float)
    if params.intensity_line is not None:
        a, b = params.intensity_line
        margin = 0.0
    else:
        if np.isfinite(i).sum() < 2:
            return np.zeros(r.shape, dtype=bool)
        a, b, sigma = fit_intensity_line(r, i)
        margin = max(params.intensity_margin_sigma * sigma, params.intensity_margin_min)
    with np.errstate(invalid="ignore"):
        return np.nan_to_num(i, nan=-np.inf) > a * r + b + margin


def accumulate(
    splits: list[ScanSplit], poses: list[Pose2], params: GuidelineConfig = GuidelineConfig()
) -> LrfCloud:
    """Step 3: stack scans into the path frame (``poses[k]`` = ``base_link`` of scan k in that frame)
    and label ground returns as guideline/asphalt with one intensity line fitted to all of them."""
    if len(splits) != len(poses):
        raise ValueError(f"{len(splits)} scans but {len(poses)} poses")
    if not splits:
        z = np.zeros((0,))
        return LrfCloud(np.zeros((0, 3)), z.astype(np.int8), z, z, z)
    pts, lat, rng, inten, ground = [], [], [], [], []
    for s, p in zip(splits, poses):
        xy = p.transform_points(s.points[:, :2])
        pts.append(np.column_stack((xy, s.points[:, 2])))
        lat.append(s.points[:, 1])
        rng.append(s.ranges)
        inten.append(s.intensities)
        ground.append(s.ground)
    points, lateral = np.vstack(pts), np.concatenate(lat)
    ranges, intensities, ground = np.concatenate(rng), np.concatenate(inten), np.concatenate(ground)
    labels = np.full(len(points), OBJECT, dtype=np.int8)
    labels[ground] = GROUND
    paint = guideline_mask(ranges[ground], intensities[ground], params)
    gi = np.flatnonzero(ground)
    labels[gi[paint]] = GUIDELINE
    return LrfCloud(points, labels, lateral, ranges, intensities)


def _band_start(cloud: LrfCloud, side: int, params: GuidelineConfig) -> float | None:
    sel = (cloud.labels == GUIDELINE) & (np.sign(cloud.lateral) == side)
    if sel.sum() < params.min_points:
        return None
    return float(np.quantile(np.abs(cloud.lateral[sel]), params.band_start_quantile))


def _groups(xy: np.ndarray, params: GuidelineConfig) -> list[np.ndarray]:
    """Connected components of the points rasterised on a grid (gaps up to ``params.gap`` bridged)."""
    lo = xy.min(axis=0) - 2 * params.gap
    idx = np.floor((xy - lo) / params.cell).astype(int)
    shape = idx.max(axis=0) + 1 + int(np.ceil(2 * params.gap / params.cell))
    grid = np.zeros((shape[1], shape[0]), dtype=np.uint8)
    grid[idx[:, 1], idx[:, 0]] = 255
    k = 2 * int(np.ceil(params.gap / (2 * params.cell))) + 1
    bridged = cv2.dilate(grid, np.ones((k, k), np.uint8))
    _, lab = cv2.connectedComponents(bridged, connectivity=8)
    point_lab = lab[idx[:, 1], idx[:, 0]]
    return [np.flatnonzero(point_lab == v) for v in np.unique(point_lab)]


def detect_guidelines(cloud: LrfCloud, params: GuidelineConfig = GuidelineConfig()) -> list[Guideline]:
    """Step 4: guideline points within ``band`` of each side's nearest guideline → one Guideline per
    group, endpoints along the group's principal axis; sorted by side then path x."""
    out: list[Guideline] = []
    for side in (1, -1):
        start = _band_start(cloud, side, params)
        if start is None:
            continue
        lat = np.abs(cloud.lateral)
        sel = (cloud.labels == GUIDELINE) & (np.sign(cloud.lateral) == side)
        sel &= (lat >= start - params.cell) & (lat <= start + params.band)
        xy = cloud.points[sel, :2]
        if len(xy) < params.min_points:
            continue
        for g in _groups(xy, params):
            if len(g) < params.min_points:
                continue
            pts = xy[g]
            c = pts.mean(axis=0)
            _, _, vt = np.linalg.svd(pts - c, full_matrices=False)
            d = vt[0]
            t = (pts - c) @ d
            a, b = c + t.min() * d, c + t.max() * d
            if np.hypot(*(b - a)) < params.min_length:
                continue
            if np.degrees(np.arccos(min(1.0, abs(d[1])))) > params.max_tilt_deg:
                continue
            if abs(a[1]) > abs(b[1]):  # p0 is the end nearer the path (smaller |y| in the path frame)
                a, b = b, a
            out.append(
                Guideline(tuple(map(float, a)), tuple(map(float, b)), tuple(map(float, c)), side, len(g))
            )
    out.sort(key=lambda g: (-g.side, g.centroid[0]))
    return out


def pair_guidelines(
    guidelines: list[Guideline], cloud: LrfCloud, params: GuidelineConfig = GuidelineConfig()
) -> list[SpotBounds]:
    """Step 5: neighbouring guidelines of one side (by mean path x) whose spacing lies in
    ``spot_width`` bound a spot."""
    spots: list[SpotBounds] = []
    for side in (1, -1):
        lines = sorted((g for g in guidelines if g.side == side), key=lambda g: g.centroid[0])
        start = _band_start(cloud, side, params)
        for lo, hi in itertools.pairwise(lines):
            if params.spot_width[0] <= hi.centroid[0] - lo.centroid[0] <= params.spot_width[1]:
                spots.append(SpotBounds(lo, hi, side, float(start)))
    return spots


def spot_vehicle_points(
    cloud: LrfCloud, spots: list[SpotBounds], params: GuidelineConfig = GuidelineConfig()
) -> list[SpotScan]:
    """Step 6: object points between each pair of guidelines (on the spot's side, from
    ``aisle_overhang`` before the band start to ``spot_depth`` beyond it, at least
    ``vehicle_min_height`` high) are that spot's vehicle; ``min_vehicle_points`` of them make it occupied."""
    obj = (cloud.labels == OBJECT) & (cloud.points[:, 2] >= params.vehicle_min_height)
    out = []
    for s in spots:
        lat = cloud.lateral * s.side
        sel = obj & (lat >= s.band_start - params.aisle_overhang) & (lat <= s.band_start + params.spot_depth)
        p = cloud.points[sel]
        x_lo, x_hi = s.lower.x_at(p[:, 1]), s.upper.x_at(p[:, 1])
        between = (p[:, 0] > x_lo) & (p[:, 0] < x_hi)
        out.append(SpotScan(s, p[between], bool(between.sum() >= params.min_vehicle_points)))
    return out


def extract_spots(
    splits: list[ScanSplit], poses: list[Pose2], params: GuidelineConfig = GuidelineConfig()
) -> tuple[LrfCloud, list[Guideline], list[SpotScan]]:
    """Steps 3–6 in order: accumulate, detect guidelines, pair them, collect each spot's vehicle points."""
    cloud = accumulate(splits, poses, params)
    lines = detect_guidelines(cloud, params)
    spots = pair_guidelines(lines, cloud, params)
    return cloud, lines, spot_vehicle_points(cloud, spots, params)


# ------------------------------------------------------------------------------------------------
# The guideline map: every paint return of a patrol, in ``map``, as line segments (laser-only spots)


class IntensityCurve:
    """Asphalt intensity against range, learnt online in bounded memory (the guideline map's
    generalisation of step 2's straight line: a real or simulated LRF's intensity falls with range
    and incidence faster than linearly, so one line marks far asphalt as paint or misses far paint).

    Per ``bin_m`` range bin, a histogram of ground-return intensities on ``levels`` levels over [0, ``i_max``]
    (intensities are in the sensor's own units: 0–1 in the sim, raw counts from a Hokuyo; ``i_max`` None takes
    4× the 99th percentile of the first returns added; brighter returns count in the top level, which only
    paint reaches); :meth:`fit` gives per bin the median and the spread σ of the returns *below* it (paint is
    the bright minority), clipped at 3σ and refitted, as in :func:`fit_intensity_line`; :meth:`residual` is
    (intensity − median(range)) / σ(range), interpolated between bins.
    """

    def __init__(
        self,
        bin_m: float = 0.25,
        max_range: float = 15.0,
        i_max: float | None = None,
        levels: int = 1000,
        min_count: int = 50,
    ) -> None:
        self.bin_m, self.i_max, self.levels, self.min_count = bin_m, i_max, levels, min_count
        self._hist = np.zeros((int(np.ceil(max_range / bin_m)), levels), dtype=np.int64)
        self._count = 0
        self._fit: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    @property
    def count(self) -> int:
        """Returns added so far."""
        return self._count

    def add(self, ranges: np.ndarray, intensities: np.ndarray) -> None:
        r, i = np.asarray(ranges, float).ravel(), np.asarray(intensities, float).ravel()
        ok = np.isfinite(r) & np.isfinite(i) & (r >= 0)
        if not ok.any():
            return
        if self.i_max is None:
            self.i_max = 4.0 * max(float(np.percentile(i[ok], 99)), 1e-9)
        rb = np.minimum((r[ok] / self.bin_m).astype(np.int64), len(self._hist) - 1)
        ib = np.clip((i[ok] / self.i_max * self.levels).astype(np.int64), 0, self.levels - 1)
        np.add.at(self._hist, (rb, ib), 1)
        self._count += len(rb)

    def fit(self, refresh: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(range bin centres [m], median intensity, σ) of the bins with ``min_count`` returns;
        ``refresh`` False reuses the last fit (if any) while returns keep arriving."""
        if self._fit is not None and not refresh:
            return self._fit
        if self.i_max is None:  # nothing added yet
            return np.zeros(0), np.zeros(0), np.zeros(0)
        v = (np.arange(self.levels) + 0.5) * self.i_max / self.levels
        c, med, sig = [], [], []
        floor = self.i_max / self.levels
        for b, h in enumerate(self._hist):
            if h.sum() < self.min_count:
                continue
            keep = np.ones(self.levels, bool)
            for _ in range(3):
                w = h * keep
                cum = np.cumsum(w)
                m = v[int(np.searchsorted(cum, 0.5 * cum[-1]))]
                lo = w * (v <= m)
                s = max(float(np.sqrt((lo * (v - m) ** 2).sum() / max(lo.sum(), 1))), floor)
                keep = np.abs(v - m) <= 3.0 * s
            c.append((b + 0.5) * self.bin_m)
            med.append(m)
            sig.append(s)
        self._fit = (np.array(c), np.array(med), np.array(sig))
        return self._fit

    def residual(self, ranges: np.ndarray, intensities: np.ndarray, refresh: bool = True) -> np.ndarray:
        """(intensity − asphalt median) / σ at each return's range; NaN before any bin is filled."""
        c, med, sig = self.fit(refresh)
        r, i = np.asarray(ranges, float), np.asarray(intensities, float)
        if len(c) == 0:
            return np.full(r.shape, np.nan)
        return (i - np.interp(r, c, med)) / np.interp(r, c, sig)


@dataclass(frozen=True)
class PaintMapConfig:
    """The guideline map. ``paint_sigma``: a ground return is paint when its intensity lies this many
    σ above the asphalt curve; ``candidate_sigma``: looser bound for keeping a return while the curve
    is still being learnt; ``warmup``: returns the curve sees before it is trusted for that; ``max_z``:
    |height| [m] of a paint return (kerb faces and tops, which can be brighter than asphalt, stay out);
    ``cell`` [m]: raster of the paint returns (one return marks a cell: at 7 m to the side the beams
    are ~0.17 m apart on the ground); Hough and clustering on that raster as in the camera pipeline
    (``rho`` = ``cell``, 0.5°, ``threshold`` votes, fragments of ``min_length`` with gaps up to
    ``max_gap``; lines shorter than ``min_line`` or of fewer than ``min_support`` fragments dropped)."""

    paint_sigma: float = 4.0
    candidate_sigma: float = 2.0
    warmup: int = 20000
    max_z: float = 0.05
    cell: float = 0.05
    threshold: int = 12
    min_length: float = 0.4
    max_gap: float = 0.3
    min_line: float = 0.6
    min_support: int = 2


def paint_lines(points_xy: np.ndarray, params: PaintMapConfig = PaintMapConfig(), frame: str = "map") -> list:
    """Line segments (``perception.types.LineSegment`` in ``frame``) through paint returns (N,2) [m]:
    rasterised on a ``params.cell`` grid, dilated by one cell, then the camera pipeline's PPHT,
    pose-based clustering and junction snapping (``perception.lines``, ``perception.clustering``).
    Empty input: []."""
    from perception.camera import BevSpec
    from perception.clustering import ClusterConfig, cluster_fragments, snap_junctions
    from perception.lines import HoughConfig, detect_fragments, fragment_components
    from perception.types import LineSegment

    pts = np.asarray(points_xy, float).reshape(-1, 2)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) < 2:
        return []
    lo, hi = pts.min(axis=0) - 1.0, pts.max(axis=0) + 1.0
    spec = BevSpec(
        x_min=float(lo[0]), x_max=float(hi[0]), y_min=float(lo[1]), y_max=float(hi[1]), m_per_px=params.cell
    )
    rows, cols = spec.shape
    rc = np.floor(spec.base_to_bev(pts) + 0.5).astype(np.int64)
    ok = (rc[:, 0] >= 0) & (rc[:, 0] < rows) & (rc[:, 1] >= 0) & (rc[:, 1] < cols)
    mask = np.zeros((rows, cols), np.uint8)
    mask[rc[ok, 0], rc[ok, 1]] = 255
    mask = cv2.dilate(mask, np.ones((3, 3), np.uint8))
    hough = HoughConfig(
        rho=params.cell,
        theta_deg=0.5,
        threshold=params.threshold,
        min_length=params.min_length,
        max_gap=params.max_gap,
    )
    fragments = detect_fragments(mask, spec, hough)
    _, labels = cv2.connectedComponents(mask, connectivity=8)
    clustering = ClusterConfig(
        max_offset=0.08,
        max_offset_connected=0.2,
        max_gap=0.6,
        pixel_size=params.cell,
        min_length=params.min_line,
        min_support=params.min_support,
    )
    lines = snap_junctions(
        cluster_fragments(fragments, clustering, fragment_components(fragments, labels, spec)), clustering
    )
    # the 3×3 dilation widens every line by two cells
    return [
        LineSegment(
            s.p0, s.p1, width=max(s.width - 2 * params.cell, params.cell), support=s.support, frame=frame
        )
        for s in lines
    ]
