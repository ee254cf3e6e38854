"""Vehicle detection → footprints (oriented boxes on the ground).

Two routes to the same :class:`perception.types.Footprint` in ``base_link``:

* **monocular** (:func:`detect_vehicles_mono`): connected components of the segmenter's vehicle mask →
  ground-contact pixels (the lowest vehicle pixel of each column, where the pixel below is ground or
  marking) → IPM onto z = 0 (:func:`perception.camera.pixel_to_ground`) → oriented box fit;
* **RGB-D** (:func:`detect_vehicles_rgbd`): depth → point cloud (:func:`perception.camera.depth_to_points`)
  → ground removal (height above a robustly fitted ground plane) → clustering (connected components of
  a bird's-eye occupancy grid) → oriented box fit.

The box fit (:func:`fit_footprint`) is an L-shape fit of the visible outline (search over box angles,
``cv2.minAreaRect`` as one candidate). A sensor sees a vehicle's near faces, and only part of what lies
behind them (a car seen end-on shows its front and the bonnet up to the cabin): the side along the line
of sight, or the one not seen at all, is completed with the prior vehicle size away from the sensor,
from a near face found robustly through the range noise, and the confidence drops.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from perception.camera import depth_to_points, pixel_to_ground
from perception.geometry import CameraIntrinsics, Mount, wrap_angle
from perception.types import Footprint, SegClass


@dataclass(frozen=True)
class VehicleConfig:
    """Detection parameters (lengths [m]).

    min_height / max_height: RGB-D points this high above the ground plane are vehicle candidates.
    ground_band: points below it (base_link z) seed the ground-plane fit; fit_ground: fit the plane
        (copes with pitch/roll error of the mount) instead of taking z = 0.
    cell / gap: bird's-eye grid cell and the largest gap bridged inside one cluster.
    min_points: clusters with fewer points (or mono outlines with fewer contact pixels) are dropped.
    min_size / max_size: clusters whose longer side is outside this range are not vehicles (poles,
        walls, buildings).
    degenerate: a box side shorter than this was not seen (one face seen: it is the depth axis of
        :func:`fit_footprint`); complete_frac: a depth extent shorter than this share of the prior size
        (prior_width or prior_length, whichever the seen side is not) is completed to it, and one longer
        than max_depth_frac of it cut to it (two vehicles one behind the other, e.g. nose to nose across a
        back line, that range noise has smeared into one cluster: the near one is kept); face_slab /
        face_quantile: how :func:`fit_footprint` finds the near face and far end through range noise;
        edge_px: RGB-D clusters with a pixel this close to the image's left or right edge are cut off by
        it, and their short side along the view is not completed.
    max_range: RGB-D points farther from the camera are ignored (depth noise grows with range).
    stride: RGB-D depth subsampling; min_mask_area: mono mask components smaller than this [px] are
        dropped; contact_max_slope: see :func:`contact_pixels`; full_points: points for full confidence.
    contact_height: height [m] of a vehicle's lowest visible edge, where the mono contact rays are
        intersected: the twin's box vehicles have 0.12 m ground clearance (``sim.world.mjcf``); a real car
        shows tyres (0) and sills/bumpers (~0.15–0.3 m) as its lowest pixels.
    """

    min_height: float = 0.25
    max_height: float = 2.6
    ground_band: float = 0.15
    fit_ground: bool = True
    cell: float = 0.10
    gap: float = 0.20
    min_points: int = 25
    min_size: float = 0.8
    max_size: float = 7.5
    degenerate: float = 0.5
    complete_frac: float = 0.85
    max_depth_frac: float = 1.25
    edge_px: int = 4
    face_slab: float = 0.5
    face_quantile: float = 0.05
    prior_length: float = 4.6
    prior_width: float = 1.85
    max_range: float = 12.0
    stride: int = 2
    min_mask_area: int = 150
    contact_max_slope: float = 3.0
    contact_height: float = 0.12
    full_points: int = 400


def fit_footprint(
    xy: np.ndarray,
    sensor_xy: tuple[float, float],
    params: VehicleConfig = VehicleConfig(),
    base_conf: float = 1.0,
    complete: bool = True,
) -> Footprint | None:
    """Oriented box [m] of a vehicle's visible ground outline or points ``xy`` (N,2) in ``base_link``.

    A sensor sees a vehicle's near faces and, behind them, whatever the vehicle's own body does not
    hide, so the box is fitted in the frame of the L-shape fit's axes with one of them, the *depth axis*,
    taken as cut off at its far end: the axis whose extent is shorter than ``params.degenerate`` (one
    face seen), else the axis closer to the line of sight. Along it the near face is the median of the
    points within ``face_slab`` of the ``face_quantile`` point (range noise would pull a minimum 2–3 σ
    towards the sensor, 0.5 m at 8 m for a D455; the near face of a car seen end-on is a wall of points)
    and the far end that quantile from the other side (no face is seen there);
    across it the points' extent is taken as seen. Is the depth extent shorter than ``complete_frac`` of
    what the vehicle should have there (the prior width if the other side is a length, else the prior
    length), the box is completed to that size away from the sensor; is it longer than ``max_depth_frac``
    of it, the points are two vehicles one behind the other, merged by range noise, and the box is the
    near one's, cut to that size.

    ``complete=False`` (the view is cut by the image's edge, so a short side may be a cut one): only a side
    not seen at all is completed.

    ``yaw`` is along the box's long side, wrapped to (-π/2, π/2]. Confidence is ``base_conf`` ×
    point-count factor × (0.6 if completed or cut). None if there are too few points or the box is too
    small or too big for a vehicle.
    """
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    xy = xy[np.all(np.isfinite(xy), axis=1)]
    if len(xy) < max(3, params.min_points):
        return None
    a = _box_angle(xy)
    axes = np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]])
    m = xy.mean(axis=0)
    t = (xy - m) @ axes.T  # (N, 2) coordinates along the two axes
    span = t.max(axis=0) - t.min(axis=0)
    ray = m - np.asarray(sensor_xy, dtype=np.float64)
    one_face = bool(span.min() < params.degenerate)
    k = int(np.argmin(span)) if one_face else int(np.argmax(np.abs(axes @ ray)))
    lat = 1 - k
    away = np.sign(axes[k] @ ray) or 1.0
    depth = away * t[:, k]  # grows away from the sensor
    q_near, far = np.quantile(depth, [params.face_quantile, 1.0 - params.face_quantile])
    near = float(np.median(depth[depth <= q_near + params.face_slab]))
    ext = np.zeros(2)
    ext[k], ext[lat] = max(float(far) - near, 0.0), span[lat]
    if ext.max() > params.max_size or ext.max() < params.min_size:
        return None
    expected = (
        params.prior_width
        if ext[lat] > (params.prior_length + params.prior_width) / 2.0
        else params.prior_length
    )
    short, long_ = ext[k] < params.complete_frac * expected, ext[k] > params.max_depth_frac * expected
    completed = bool(long_ or (short and (complete or one_face)))
    if completed:
        ext[k] = expected
    c = m + axes[k] * away * (near + ext[k] / 2.0) + axes[lat] * (t[:, lat].max() + t[:, lat].min()) / 2.0
    long_ax = int(np.argmax(ext))
    d = axes[long_ax]
    yaw = float(wrap_angle(np.arctan2(d[1], d[0])))
    if yaw <= -np.pi / 2 or yaw > np.pi / 2:
        yaw = float(wrap_angle(yaw + np.pi))
    conf = base_conf * min(1.0, len(xy) / params.full_points) * (0.6 if completed else 1.0)
    return Footprint(
        (float(c[0]), float(c[1])), float(ext[long_ax]), float(ext[1 - long_ax]), yaw, float(conf)
    )


def _box_angle(xy: np.ndarray, d0: float = 0.02) -> float:
    """Box orientation [rad] in [0, π/2) by L-shape fitting (Zhang et al., "Efficient L-shape fitting
    for vehicle detection using laser scanners", IV 2017, closeness criterion).

    ``cv2.minAreaRect`` alone is wrong for a sensor's view of a vehicle: the visible outline is an L
    whose convex hull is a triangle, and the smallest rectangle around a triangle need not be aligned
    with its legs. Candidates: every 1° and the minAreaRect angle, refined to 0.1°; each scores
    Σ 1 / max(distance to the nearest box edge, d0 [m]) over the points (:func:`_closeness`, picked by
    :func:`_best_angle`).
    """
    xy = xy - xy.mean(axis=0)
    ang = np.radians(cv2.minAreaRect(xy.astype(np.float32))[2]) % (np.pi / 2)
    coarse = np.concatenate((np.radians(np.arange(0.0, 90.0, 1.0)), [ang]))
    best = coarse[_best_angle(xy, coarse, d0)]
    fine = best + np.radians(np.arange(-1.0, 1.05, 0.1))
    return float(fine[_best_angle(xy, fine, d0)] % (np.pi / 2))


def _closeness(xy: np.ndarray, th: np.ndarray, d0: float) -> np.ndarray:
    """(K,) closeness scores of the centred (N,2) points ``xy`` [m] for box angles ``th`` (K,) [rad],
    float64."""
    c, s = np.cos(th), np.sin(th)
    p1 = xy @ np.vstack((c, s))  # (N, K)
    p2 = xy @ np.vstack((-s, c))
    d1 = np.minimum(p1 - p1.min(axis=0), p1.max(axis=0) - p1)
    d2 = np.minimum(p2 - p2.min(axis=0), p2.max(axis=0) - p2)
    return (1.0 / np.maximum(np.minimum(d1, d2), d0)).sum(axis=0)


def _closeness32(xy: np.ndarray, th: np.ndarray, d0: float, block: int = 32) -> np.ndarray:
    """:func:`_closeness` in float32, angles-major and ``block`` angles at a time (each block's
    projections stay in cache): 5-8× faster on clouds of thousands of points, relative error ~1e-6."""
    x32 = np.ascontiguousarray(xy.T, dtype=np.float32)  # (2, N)
    out = np.empty(len(th))
    for i in range(0, len(th), block):
        t = th[i : i + block]
        k = len(t)
        c, s = np.cos(t).astype(np.float32), np.sin(t).astype(np.float32)
        w = np.empty((2 * k, 2), np.float32)
        w[:k, 0], w[:k, 1], w[k:, 0], w[k:, 1] = c, s, -s, c
        p = w @ x32  # (2K, N): projections on both box axes of each angle
        lo, hi = p.min(axis=1, keepdims=True), p.max(axis=1, keepdims=True)
        d = p - lo
        np.subtract(hi, p, out=p)
        np.minimum(d, p, out=d)  # distance to the nearer of the two edges across each axis
        e = np.minimum(d[:k], d[k:])
        np.maximum(e, np.float32(d0), out=e)
        np.divide(np.float32(1.0), e, out=e)
        out[i : i + k] = e.sum(axis=1, dtype=np.float64)
    return out


# The float32 screen's relative error bound: a term 1 / max(d, d0) is off by at most (error of d) / d0
# ≈ 2e-6 m / 0.02 m = 1e-4 for clouds a few metres across; measured 2e-6 on the twin's vehicles.
_SCREEN_MARGIN = 1e-3


def _best_angle(xy: np.ndarray, th: np.ndarray, d0: float) -> int:
    """Index of the highest :func:`_closeness` score among the angles ``th`` (the first of equal ones, as
    ``np.argmax``). Screened in float32; the angles within ``_SCREEN_MARGIN`` of the best screened score
    are scored again in float64, so the pick is the float64 one."""
    s = _closeness32(xy, th, d0)
    cand = np.flatnonzero(s >= s.max() * (1.0 - _SCREEN_MARGIN))
    if len(cand) == 1:
        return int(cand[0])
    return int(cand[int(np.argmax(_closeness(xy, th[cand], d0)))])


# --------------------------------------------------------------------------------------------- mono


def contact_pixels(mask: np.ndarray, label_img: np.ndarray, label: int, max_slope: float = 3.0) -> np.ndarray:
    """(N,2) pixels (u, v) [px] where component ``label`` of ``label_img`` touches the ground.

    The lowest pixel of each of its columns, kept only if the pixel below is GROUND or MARKING in
    ``mask`` (not another vehicle or object occluding it, not the image border); then only the chain
    of columns through the lowest pixel whose row changes by at most ``max_slope`` px per column:
    the bottom edges of a vehicle project to gently sloping lines, while the columns beyond its outer
    vertical edges have their lowest pixel in the air (the edge leans outwards under camera pitch).
    v is the pixel's lower edge."""
    ys, xs = np.nonzero(label_img == label)
    if len(xs) == 0:
        return np.zeros((0, 2))
    order = np.lexsort((-ys, xs))  # per column, the largest row first
    xs, ys = xs[order], ys[order]
    first = np.ones(len(xs), dtype=bool)
    first[1:] = xs[1:] != xs[:-1]
    u, v = xs[first], ys[first]
    h = mask.shape[0]
    inside = v + 1 < h
    u, v = u[inside], v[inside]
    below = mask[v + 1, u]
    ok = (below == SegClass.GROUND) | (below == SegClass.MARKING)
    u, v = u[ok].astype(np.float64), v[ok].astype(np.float64)
    if len(u) == 0:
        return np.zeros((0, 2))
    steep = np.abs(np.diff(v)) > max_slope * np.diff(u)
    run = np.concatenate(([0], np.cumsum(steep)))
    keep = run == run[int(np.argmax(v))]
    return np.column_stack((u[keep], v[keep] + 0.5))


def detect_vehicles_mono(
    mask: np.ndarray, intr: CameraIntrinsics, mount: Mount, params: VehicleConfig = VehicleConfig()
) -> list[Footprint]:
    """Footprints [m] in ``base_link`` from an H×W SegClass mask of the camera ``intr``/``mount``.

    A mask at another resolution than ``intr`` uses ``intr.scaled``. One footprint per vehicle-mask
    component; vehicles that touch in the image merge into one component (a known limit).
    """
    mask = np.asarray(mask)
    if mask.ndim != 2 or mask.size == 0:
        return []
    h, w = mask.shape
    if (w, h) != (intr.width, intr.height):
        intr = intr.scaled(w, h)
    veh = (mask == SegClass.VEHICLE).astype(np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(veh, connectivity=8)
    out = []
    for k in range(1, n):
        if stats[k, cv2.CC_STAT_AREA] < params.min_mask_area:
            continue
        uv = contact_pixels(mask, lab, k, params.contact_max_slope)
        if len(uv) < 3:
            continue
        # rays meet the plane z = contact_height: the same as the ground for a camera that much lower
        low = Mount(mount.x, mount.y, mount.z - params.contact_height, mount.roll, mount.pitch, mount.yaw)
        xy = pixel_to_ground(uv, intr, low)
        xy = xy[np.all(np.isfinite(xy), axis=1)]
        rng = np.hypot(xy[:, 0] - mount.x, xy[:, 1] - mount.y)
        xy = xy[rng <= params.max_range]
        fp = fit_footprint(xy, (mount.x, mount.y), _mono_params(params), base_conf=0.8)
        if fp is not None:
            out.append(fp)
    return out


def _mono_params(p: VehicleConfig) -> VehicleConfig:
    # a contact outline has one point per image column: fewer points than a cloud
    return VehicleConfig(
        **{**p.__dict__, "min_points": min(p.min_points, 10), "full_points": min(p.full_points, 60)}
    )


# --------------------------------------------------------------------------------------------- RGB-D


def ground_height(points: np.ndarray, params: VehicleConfig = VehicleConfig()) -> np.ndarray:
    """Height [m] of each (N,3) ``base_link`` point above the ground plane.

    With ``params.fit_ground`` the plane z = a·x + b·y + c is fitted by least squares to the points
    below ``ground_band`` and refitted twice on the inliers within 5 cm (falls back to z = 0 with
    fewer than 50 candidate points).
    """
    z = points[:, 2]
    if not params.fit_ground:
        return z.copy()
    cand = points[np.abs(z) < params.ground_band]
    if len(cand) < 50:
        return z.copy()
    coef = np.array([0.0, 0.0, 0.0])
    for _ in range(3):
        coef = _plane_fit(cand)
        res = np.abs(cand[:, 0] * coef[0] + cand[:, 1] * coef[1] + coef[2] - cand[:, 2])
        inl = res < 0.05
        if inl.sum() < 50:
            break
        cand = cand[inl]
    return z - (coef[0] * points[:, 0] + coef[1] * points[:, 1] + coef[2])


def _plane_fit(p: np.ndarray) -> np.ndarray:
    """(a, b, c) of the least-squares plane z = a·x + b·y + c through the (N,3) points [m], by the normal
    equations on the centred points (well conditioned: a sensor's ground points span metres in x and y;
    agrees with an SVD solve to ~1e-12 m over a 10 m cloud), falling back to the SVD solve when the points
    do not span a plane."""
    m = p.mean(axis=0)
    q = p - m
    xx, yy, xy = q[:, 0] @ q[:, 0], q[:, 1] @ q[:, 1], q[:, 0] @ q[:, 1]
    xz, yz = q[:, 0] @ q[:, 2], q[:, 1] @ q[:, 2]
    det = xx * yy - xy * xy
    if not det > 1e-9 * max(xx * yy, 1e-300):
        a = np.column_stack((p[:, 0], p[:, 1], np.ones(len(p))))
        return np.linalg.lstsq(a, p[:, 2], rcond=None)[0]
    a_ = (yy * xz - xy * yz) / det
    b_ = (xx * yz - xy * xz) / det
    return np.array([a_, b_, m[2] - a_ * m[0] - b_ * m[1]])


def cluster_points(xy: np.ndarray, params: VehicleConfig = VehicleConfig()) -> list[np.ndarray]:
    """Index arrays of (N,2) points [m] grouped by connected components of a bird's-eye occupancy grid
    (cell ``params.cell``, gaps up to ``params.gap`` bridged)."""
    if len(xy) == 0:
        return []
    lo = xy.min(axis=0)
    idx = np.floor((xy - lo) / params.cell).astype(np.int64)
    pad = int(np.ceil(params.gap / params.cell))
    idx += pad
    shape = idx.max(axis=0) + 1 + pad
    if shape[0] * shape[1] > 4_000_000:
        raise ValueError(
            f"cluster grid too large ({shape[0]}x{shape[1]} cells): limit max_range or raise cell"
        )
    grid = np.zeros((int(shape[1]), int(shape[0])), dtype=np.uint8)
    grid[idx[:, 1], idx[:, 0]] = 255
    k = 2 * int(np.ceil(params.gap / (2 * params.cell))) + 1
    bridged = cv2.dilate(grid, np.ones((k, k), np.uint8)) if k > 1 else grid
    _, lab = cv2.connectedComponents(bridged, connectivity=8)
    pl = lab[idx[:, 1], idx[:, 0]]
    order = np.argsort(pl, kind="stable")
    cuts = np.flatnonzero(np.diff(pl[order])) + 1
    return [g for g in np.split(order, cuts) if len(g)]


def detect_vehicles_rgbd(
    depth: np.ndarray,
    intr: CameraIntrinsics,
    mount: Mount,
    params: VehicleConfig = VehicleConfig(),
    vehicle_mask: np.ndarray | None = None,
) -> list[Footprint]:
    """Footprints [m] in ``base_link`` from an H×W optical-axis depth image [m] (NaN/≤0 = invalid).

    ``vehicle_mask`` (H×W bool or SegClass) optionally restricts the points to vehicle pixels. An
    empty, all-invalid or all-NaN depth image gives no detections.
    """
    depth = np.asarray(depth)
    if depth.ndim != 2 or depth.size == 0:
        return []
    if not np.issubdtype(depth.dtype, np.floating):
        depth = depth.astype(np.float64)
    h, w = depth.shape
    if (w, h) != (intr.width, intr.height):
        intr = intr.scaled(w, h)
    if vehicle_mask is not None:
        vm = np.asarray(vehicle_mask)
        keep = vm if vm.dtype == bool else vm == SegClass.VEHICLE
        depth = np.where(keep, depth, np.nan)
    pts, uv = depth_to_points(depth, intr, mount, stride=params.stride, return_pixels=True)
    if len(pts) == 0:
        return []
    near = np.hypot(pts[:, 0] - mount.x, pts[:, 1] - mount.y) <= params.max_range
    pts, uv = pts[near], uv[near]
    if len(pts) == 0:
        return []
    hgt = ground_height(pts, params)
    keep = (hgt > params.min_height) & (hgt < params.max_height)
    obj, u = pts[keep], uv[keep, 0]
    # a vehicle the image's left or right edge cuts off: its extent along the view is not what it hides
    at_edge = (u < params.edge_px) | (u >= w - params.edge_px)
    out = []
    for g in cluster_points(obj[:, :2], params):
        fp = fit_footprint(obj[g, :2], (mount.x, mount.y), params, complete=not at_edge[g].any())
        if fp is not None:
            out.append(fp)
    return out
