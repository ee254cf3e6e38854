"""Line detection on the filtered BEV: OpenCV's progressive probabilistic Hough transform
(PPHT, ``cv2.HoughLinesP``) with its parameters in metres, returning fragments in ``base_link``.

A painted line several pixels wide gives several PPHT fragments (along its edges and centre, split at gaps);
``perception.clustering`` groups them back into one segment per line.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from perception.camera import BevSpec, project_points
from perception.types import LineSegment, SegClass, segment_arrays


@dataclass(frozen=True)
class HoughConfig:
    """rho: distance resolution [m]; theta_deg: angle resolution [deg]; threshold: accumulator votes [-];
    min_length: shortest fragment [m]; max_gap: largest gap bridged inside a fragment [m];
    downsample: run PPHT on the mask block-max-pooled by this factor (fewer pixels, coarser fragments;
    ``refine_lines`` then re-fits the clustered lines on the full-resolution mask). 2 makes PPHT ~3x
    faster with the same accuracy on the rendered test lots, but on the harder rasterised layouts double
    lines 0.1 m apart then merged in ~30 % of them (the clustering thresholds are tuned for 1).

    PPHT's cost grows with paint pixels x angle bins. theta_deg = 1.0 halves it, but its corridors then
    drift up to 0.5 deg off a line's true direction, and on the test scenes double lines 0.1 m apart merged
    in 3 of 40 layouts (0 of 40 at 0.5 deg). Hough on edge or ridge pixels only was faster still and
    lost lines."""

    rho: float = 0.02
    theta_deg: float = 0.5
    threshold: int = 20
    min_length: float = 0.3
    max_gap: float = 0.06
    downsample: int = 1


def detect_fragments(bev: np.ndarray, spec: BevSpec, config: HoughConfig = HoughConfig()) -> np.ndarray:
    """PPHT fragments of a binary BEV mask (nonzero = paint) as an (N,2,2) array of endpoints
    ``[[x0, y0], [x1, y1]]`` [m] in ``base_link``. An empty mask gives an empty (0,2,2) array.

    PPHT is randomised inside OpenCV (its own fixed-seed RNG, so repeatable for the same image).
    """
    ds = max(1, int(config.downsample))
    m = spec.m_per_px * ds
    mask = bev if bev.dtype == np.uint8 else (bev > 0).astype(np.uint8)
    if ds > 1:
        rows, cols = (mask.shape[0] // ds) * ds, (mask.shape[1] // ds) * ds
        pooled = cv2.resize(mask[:rows, :cols], (cols // ds, rows // ds), interpolation=cv2.INTER_AREA)
        mask = cv2.compare(pooled, 0, cv2.CMP_GT)
    found = cv2.HoughLinesP(
        mask,
        rho=max(config.rho / m, 1e-3),
        theta=np.radians(config.theta_deg),
        threshold=int(config.threshold),
        minLineLength=config.min_length / m,
        maxLineGap=config.max_gap / m,
    )
    if found is None:
        return np.zeros((0, 2, 2))
    seg = found.reshape(-1, 4).astype(np.float64) * ds + (ds - 1) / 2.0  # (col, row) pairs, full resolution
    rc = np.column_stack((seg[:, 1], seg[:, 0], seg[:, 3], seg[:, 2])).reshape(-1, 2)
    return spec.bev_to_base(rc).reshape(-1, 2, 2)


def refine_lines(
    segments: list[LineSegment], bev: np.ndarray, spec: BevSpec, min_pixels: int = 8, passes: int = 1
) -> list[LineSegment]:
    """Re-fit each line on the paint pixels of the full-resolution BEV mask inside its band.

    The band is the line's width (at least 0.06 m) plus two pixels each side, and its length plus three
    pixels at each end. The pixels in it, taken as the paint's area, give the centre line by PCA (exact
    for a filled stripe), the endpoints as their extreme projections plus half a pixel, and the width as
    sqrt(12) x the standard deviation of their lateral offsets (paint spread evenly across its width).
    ``passes`` > 1 repeats this on the previous pass's line, which narrows a rough band that grazed a
    neighbour (clustered lines are within ~2 cm: one pass gave the same results on the test layouts).
    Lines with fewer than ``min_pixels`` pixels in the band are kept as they are. Pixels of a crossing
    line inside the band pull an end to that line's far edge: run
    ``perception.clustering.snap_junctions`` afterwards.
    """
    out = []
    for sg in segments:
        for _ in range(max(1, passes)):
            sg = _refine_one(sg, bev, spec, min_pixels)
        out.append(sg)
    return out


def _refine_one(sg: LineSegment, bev: np.ndarray, spec: BevSpec, min_pixels: int) -> LineSegment:
    """One refit pass of ``refine_lines`` for one line (plain array arithmetic: runs per line per frame)."""
    m = spec.m_per_px
    rows, cols = bev.shape
    a, b = np.asarray(sg.p0, float), np.asarray(sg.p1, float)
    length = max(float(np.hypot(*(b - a))), 1e-9)
    ux, uy = (b - a) / length
    half = max(sg.width, 0.06) / 2.0 + 2.0 * m
    ext = 3.0 * m
    corners = np.array([[-ext, half], [-ext, -half], [length + ext, half], [length + ext, -half]])
    xy = a + corners[:, :1] * (ux, uy) + corners[:, 1:] * (-uy, ux)
    rc = spec.base_to_bev(xy)
    r0, c0 = np.clip(np.floor(rc.min(axis=0)).astype(int), 0, [rows, cols])
    r1, c1 = np.clip(np.ceil(rc.max(axis=0)).astype(int) + 1, 0, [rows, cols])
    rr, cc = np.nonzero(bev[r0:r1, c0:c1])
    if len(rr) < min_pixels:
        return sg
    dx = (spec.x_max - (rr + (r0 + 0.5)) * m) - a[0]
    dy = (spec.y_max - (cc + (c0 + 0.5)) * m) - a[1]
    t, s = dx * ux + dy * uy, dy * ux - dx * uy
    sel = (np.abs(s) <= half) & (t >= -ext) & (t <= length + ext)
    if np.count_nonzero(sel) < min_pixels:
        return sg
    dx, dy = dx[sel], dy[sel]
    mx, my = dx.mean(), dy.mean()
    X, Y = dx - mx, dy - my
    sxx, syy, sxy = (X * X).mean(), (Y * Y).mean(), (X * Y).mean()
    phi = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)  # principal axis of the 2x2 covariance
    dxn, dyn = np.cos(phi), np.sin(phi)
    if dxn * ux + dyn * uy < 0:
        dxn, dyn = -dxn, -dyn
    t, s = X * dxn + Y * dyn, Y * dxn - X * dyn
    c = a + (mx, my)
    d = np.array([dxn, dyn])
    p0, p1 = c + (t.min() - m / 2) * d, c + (t.max() + m / 2) * d
    width = float(np.sqrt(12.0) * s.std())  # uniform across the paint: std = w / sqrt(12)
    return LineSegment(
        (float(p0[0]), float(p0[1])), (float(p1[0]), float(p1[1])), width, sg.support, sg.frame
    )


def fragment_components(fragments: np.ndarray, labels: np.ndarray, spec: BevSpec) -> np.ndarray:
    """(N,) label of the connected paint component under each fragment's midpoint (0 if none), from the
    BEV label image ``labels`` (e.g. ``MaskFilter.apply_labelled``); input for ``cluster_fragments``."""
    f = np.asarray(fragments, dtype=np.float64).reshape(-1, 2, 2)
    if len(f) == 0:
        return np.zeros(0, dtype=np.int64)
    rc = np.rint(spec.base_to_bev(f.mean(axis=1))).astype(np.int64)
    rows, cols = labels.shape
    ok = (rc[:, 0] >= 0) & (rc[:, 0] < rows) & (rc[:, 1] >= 0) & (rc[:, 1] < cols)
    out = np.zeros(len(f), dtype=np.int64)
    out[ok] = labels[rc[ok, 0], rc[ok, 1]]
    return out


def pixel_footprint(
    points: np.ndarray, directions: np.ndarray, intr, mount, step: float = 0.01
) -> np.ndarray:
    """[m] the ground length one image pixel of the camera ``intr``/``mount`` covers at each ground point
    (N,2) [m, ``base_link``] along each unit direction (N,2): the inverse of the image's rate of change
    along it. NaN where the point is behind the camera."""
    from perception.camera import project_points

    p = np.asarray(points, float).reshape(-1, 2)
    u = np.asarray(directions, float).reshape(-1, 2)
    a = project_points(np.column_stack((p, np.zeros(len(p)))), intr, mount)
    b = project_points(np.column_stack((p + step * u, np.zeros(len(p)))), intr, mount)
    rate = np.linalg.norm(b - a, axis=1) / step  # [px/m]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(rate > 0, 1.0 / rate, np.nan)


def pull_ends(segments: list[LineSegment], intr, mount, share: float = 0.5) -> list[LineSegment]:
    """Each line's ends moved back along the line by ``share`` of the ground length of one image pixel
    there (:func:`pixel_footprint`).

    The BEV paints every mask pixel's whole ground footprint, so a line's last paint pixel in the image
    reaches on average half a pixel's footprint past the paint's end; far from the camera, along its
    line of sight, that footprint is long (0.16 m at 7 m for a 640 px, 90° camera 1 m high), and a
    stall line's far end would be mapped that much too long. Lines shorter than what would be taken
    off keep their length."""
    if not segments:
        return []
    p0, p1, length, u, _ = segment_arrays(segments)
    f0 = np.nan_to_num(pixel_footprint(p0, -u, intr, mount))
    f1 = np.nan_to_num(pixel_footprint(p1, u, intr, mount))
    cut0, cut1 = share * f0, share * f1
    ok = cut0 + cut1 < 0.5 * length
    q0 = np.where(ok[:, None], p0 + cut0[:, None] * u, p0)
    q1 = np.where(ok[:, None], p1 - cut1[:, None] * u, p1)
    return [
        replace(s, p0=(float(a[0]), float(a[1])), p1=(float(b[0]), float(b[1])))
        for s, a, b in zip(segments, q0, q1)
    ]


SEEN_BEYOND = (0.1, 0.2)
"""[m] how far beyond a line's end the ground is looked at (:func:`mark_seen_ends`): past the blur of the
paint's edge, within a stall line's spacing"""


def mark_seen_ends(
    segments: list[LineSegment],
    mask: np.ndarray,
    intr,
    mount,
    bev: BevSpec,
    beyond: tuple[float, ...] = SEEN_BEYOND,
) -> list[LineSegment]:
    """``segments`` (``base_link``) with ``seen`` set for each end: True where the points ``beyond`` [m]
    past it along the line lie inside the bird's-eye region ``bev`` and inside the image, and the ``mask``
    (``SegClass``, camera ``intr``/``mount`` at its resolution) labels them all ground.

    Every frame's end of a line is where the paint stops in view, and most frames see less than the
    whole line: the image edge, the bird's-eye region's edge or a parked car cuts it. Only an end with
    bare ground beyond it is the paint's own end; the map estimates an end from such observations
    (:class:`mapping.line_map.LineMap`) instead of from the outermost ones, which are biased outwards
    by the noise of every observation."""
    if not segments:
        return []
    mask = np.asarray(mask)
    h, w = mask.shape[:2]
    p0, p1, _, u, _ = segment_arrays(segments)
    d = np.asarray(beyond, float)
    # (2N, K, 2) points beyond each end: p0 backwards, p1 forwards
    ends = np.concatenate((p0, p1))
    out_dir = np.concatenate((-u, u))
    pts = ends[:, None, :] + d[None, :, None] * out_dir[:, None, :]
    flat = pts.reshape(-1, 2)
    inside = (
        (flat[:, 0] >= bev.x_min)
        & (flat[:, 0] <= bev.x_max)
        & (flat[:, 1] >= bev.y_min)
        & (flat[:, 1] <= bev.y_max)
    )
    uv = project_points(np.column_stack((flat, np.zeros(len(flat)))), intr, mount)
    ok = inside & np.all(np.isfinite(uv), axis=1)
    ok &= (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    ground = np.zeros(len(flat), bool)
    iu = np.where(ok, uv[:, 0], 0).astype(int)
    iv = np.where(ok, uv[:, 1], 0).astype(int)
    ground[ok] = mask[iv[ok], iu[ok]] == SegClass.GROUND
    seen = ground.reshape(len(ends), len(d)).all(axis=1)
    n = len(segments)
    return [replace(s, seen=(bool(a), bool(b))) for s, a, b in zip(segments, seen[:n], seen[n:])]


YELLOW_CHROMA = (0.12, 0.40)
"""(white, yellow) paint chroma ((R + G) / 2 − B over the brightest channel): painted white reads about
0.03, yellow about 0.8 (0.6 worn halfway to the asphalt); the score goes from 0 to 1 between these"""


def paint_colour(
    segments: list[LineSegment],
    image: np.ndarray,
    mask: np.ndarray,
    intr,
    mount,
    mask_intr=None,
    step: float = 0.05,
) -> list[LineSegment]:
    """``segments`` (``base_link``) with ``yellow`` measured in the RGB ``image``: the median chroma of the
    image pixels along each line (every ``step`` m) that the ``mask`` (``SegClass``; its camera
    ``mask_intr``, default ``intr``) labels as paint, mapped through ``YELLOW_CHROMA`` to 0 (white) … 1
    (yellow). Blue is yellow's complement, and sun, shade and worn paint scale all channels alike,
    so the ratio holds under any light. A line with no paint pixel keeps -1 (unknown)."""
    from perception.camera import project_points
    from perception.types import SegClass

    if not segments:
        return []
    mask_intr = mask_intr or intr
    h, w = image.shape[:2]
    mh, mw = mask.shape[:2]
    lo, hi = YELLOW_CHROMA
    out = []
    for sg in segments:
        a, b = np.asarray(sg.p0, float), np.asarray(sg.p1, float)
        n = max(2, int(np.ceil(np.linalg.norm(b - a) / step)) + 1)
        pts = a + (b - a) * np.linspace(0.0, 1.0, n)[:, None]
        ground = np.column_stack((pts, np.zeros(n)))
        uv = project_points(ground, intr, mount)
        muv = uv if mask_intr is intr else project_points(ground, mask_intr, mount)
        ok = np.all(np.isfinite(uv), axis=1) & np.all(np.isfinite(muv), axis=1)
        u, v = np.floor(uv[ok]).astype(int), np.floor(muv[ok]).astype(int)
        inside = (u[:, 0] >= 0) & (u[:, 0] < w) & (u[:, 1] >= 0) & (u[:, 1] < h)
        inside &= (v[:, 0] >= 0) & (v[:, 0] < mw) & (v[:, 1] >= 0) & (v[:, 1] < mh)
        u, v = u[inside], v[inside]
        paint = mask[v[:, 1], v[:, 0]] == SegClass.MARKING
        if not paint.any():
            out.append(sg)
            continue
        rgb = image[u[paint, 1], u[paint, 0]].astype(float)
        chroma = ((rgb[:, 0] + rgb[:, 1]) / 2 - rgb[:, 2]) / np.maximum(rgb.max(axis=1), 1.0)
        score = float(np.clip((np.median(chroma) - lo) / (hi - lo), 0.0, 1.0))
        out.append(replace(sg, yellow=score))
    return out
