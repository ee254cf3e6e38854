"""Multi-patrol inspection (Wanayuth et al.), the building blocks: align, match, compare, history.

Pure functions on maps and point clouds of several patrols of one lot (:mod:`mapping.history` runs
them in order):

1. :func:`align_maps` — the line-marking map of patrol t(i+1) onto that of t(i): points sampled every
   ``step`` along the mapped segments, point-to-line ICP (each source point to the nearest target
   point's segment line, linearised least squares, trimmed correspondences, shrinking gate), started
   from a few headings about the map centroid; the result is a :class:`Pose2` (target ← source) and
   the RMS point-to-line residual [m] over the inliers.
2. :func:`match_spots` — spot polygons one-to-one by IoU (after alignment, or against ground truth).
3. :func:`compare_vehicles` — the paper's test: mean nearest-point distance between the vehicle points
   seen in the two patrols (from the lesser view into the fuller one, 3D when heights are given); same
   vehicle below ``threshold`` (0.1 m); plus a size check on the points' extent along/across the stall
   and their height, so that a vehicle of another size is "different" whatever the distance, and a
   position check on the points' bounds across the stall (a same-model re-park sideways barely changes
   the nearest-point distance of the one face a side-looking laser sees). Too few points on either
   side gives ``unknown`` — the data cannot tell.
4. :func:`spot_histories` — per spot and patrol ``empty`` / ``occupied`` / ``continuing`` from the
   per-patrol occupancy and the comparisons; :func:`long_term` flags vehicles continuing too long.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from perception.geometry import Pose2


# ------------------------------------------------------------------------------------------ alignment
def segment_array(segments) -> np.ndarray:
    """(M, 2, 2) endpoints [m] from LineSegment-likes (``p0``/``p1``) or an array already."""
    if isinstance(segments, np.ndarray):
        return segments.reshape(-1, 2, 2).astype(float)
    return np.array([[s.p0, s.p1] for s in segments], float).reshape(-1, 2, 2)


def sample_segments(segments, step: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Points every ``step`` [m] along each segment (N,2) and each point's unit line normal (N,2)."""
    seg = segment_array(segments)
    pts, normals = [], []
    for a, b in seg:
        d = b - a
        length = float(np.hypot(*d))
        if length < 1e-6:
            continue
        n = max(2, int(math.ceil(length / step)) + 1)
        t = np.linspace(0.0, 1.0, n)[:, None]
        pts.append(a + t * d)
        u = d / length
        normals.append(np.repeat([[-u[1], u[0]]], n, axis=0))
    if not pts:
        return np.zeros((0, 2)), np.zeros((0, 2))
    return np.vstack(pts), np.vstack(normals)


@dataclass(frozen=True)
class Alignment:
    """``pose`` maps source-map points into the target map; ``residual`` RMS point-to-line [m] over
    ``inliers`` of ``points`` source samples; ``ok`` when enough points matched."""

    pose: Pose2
    residual: float
    inliers: int
    points: int
    ok: bool

    def as_dict(self) -> dict:
        return {
            "dx_m": self.pose.x,
            "dy_m": self.pose.y,
            "dyaw_deg": math.degrees(self.pose.yaw),
            "residual_m": self.residual,
            "inliers": self.inliers,
            "points": self.points,
            "ok": self.ok,
        }


@dataclass(frozen=True)
class AlignConfig:
    step: float = 0.05  # [m] sampling along segments
    gates: tuple[float, ...] = (1.0, 0.5, 0.25, 0.12, 0.06)  # [m] correspondence gates, coarse to fine
    iterations: int = 8  # per gate
    start_yaw_deg: tuple[float, ...] = (0.0, -4.0, 4.0)  # headings tried about the source centroid
    min_inlier_share: float = 0.3


def _icp(
    src: np.ndarray, tree: cKDTree, dst_n: np.ndarray, dst: np.ndarray, pose: np.ndarray, cfg: AlignConfig
):
    """Point-to-line ICP from ``pose`` = (x, y, yaw); returns (pose, rms, inliers)."""
    x, y, th = pose
    rms, n_in = math.inf, 0
    for gate in cfg.gates:
        for _ in range(cfg.iterations):
            c, s = math.cos(th), math.sin(th)
            p = src @ np.array([[c, s], [-s, c]]) + [x, y]
            d, idx = tree.query(p, distance_upper_bound=gate)
            ok = np.isfinite(d)
            if ok.sum() < 6:
                break
            q, nrm, ps, s0 = dst[idx[ok]], dst_n[idx[ok]], p[ok], src[ok]
            r = np.einsum("ij,ij->i", ps - q, nrm)
            # d(p)/d(theta) = R' src = (-s x - c y, c x - s y)
            dp = np.column_stack((-s * s0[:, 0] - c * s0[:, 1], c * s0[:, 0] - s * s0[:, 1]))
            J = np.column_stack((nrm, np.einsum("ij,ij->i", dp, nrm)))
            # a weak point-to-point term keeps sliding along parallel lines determined
            w = 1e-3
            JtJ = J.T @ J + w * np.diag([len(r), len(r), float((dp**2).sum())])
            Jtr = J.T @ r + w * np.array(
                [(ps - q)[:, 0].sum(), (ps - q)[:, 1].sum(), float(((ps - q) * dp).sum())]
            )
            delta = -np.linalg.solve(JtJ, Jtr)
            x, y, th = x + delta[0], y + delta[1], th + delta[2]
            rms, n_in = float(np.sqrt(np.mean(r**2))), int(ok.sum())
            if np.abs(delta[:2]).max() < 1e-5 and abs(delta[2]) < 1e-6:
                break
    return np.array([x, y, th]), rms, n_in


def align_maps(source, target, cfg: AlignConfig = AlignConfig()) -> Alignment:
    """Register the ``source`` map's segments onto the ``target`` map's: target ← source pose."""
    src, _ = sample_segments(source, cfg.step)
    dst, dst_n = sample_segments(target, cfg.step)
    if len(src) < 6 or len(dst) < 6:
        return Alignment(Pose2(0.0, 0.0, 0.0), math.inf, 0, len(src), False)
    tree = cKDTree(dst)
    centre = src.mean(axis=0)
    best = None
    for yaw0 in cfg.start_yaw_deg:
        th = math.radians(yaw0)
        c, s = math.cos(th), math.sin(th)
        t0 = centre - np.array([[c, -s], [s, c]]) @ centre  # rotate about the source centroid
        pose, rms, n_in = _icp(src, tree, dst_n, dst, np.array([t0[0], t0[1], th]), cfg)
        score = (n_in >= cfg.min_inlier_share * len(src), -rms if n_in else -math.inf, n_in)
        if best is None or score > best[0]:
            best = (score, pose, rms, n_in)
    _, pose, rms, n_in = best
    ok = n_in >= cfg.min_inlier_share * len(src)
    return Alignment(
        Pose2(float(pose[0]), float(pose[1]), math.atan2(math.sin(pose[2]), math.cos(pose[2]))),
        rms,
        n_in,
        len(src),
        ok,
    )


def align_local(
    source,
    target,
    centre,
    radius: float = 6.0,
    max_correction: float = 0.3,
    cfg: AlignConfig = AlignConfig(gates=(0.25, 0.12, 0.06), start_yaw_deg=(0.0,)),
    min_constraint: float = 0.05,
) -> Alignment:
    """A local refinement of two already aligned maps: ICP on the markings within ``radius`` [m] of
    ``centre`` only (the pose drifts along a patrol, so one global transform leaves centimetres here and
    there). Rejected (``ok`` false) when it would move more than ``max_correction`` [m]. Where the
    markings there constrain one direction only (parallel separators whose crossing lines were not
    mapped: the weaker eigenvalue of Σ n nᵀ over the target's line normals below ``min_constraint`` of
    the stronger), the correction along the unconstrained direction is dropped and no rotation is made:
    point-to-line ICP slides freely along such lines."""
    src, _ = sample_segments(source, cfg.step)
    dst, dst_n = sample_segments(target, cfg.step)
    c = np.asarray(centre, float)
    ks = np.hypot(*(src - c).T) <= radius if len(src) else np.zeros(0, bool)
    kd = np.hypot(*(dst - c).T) <= radius + 1.0 if len(dst) else np.zeros(0, bool)
    src, dst, dst_n = src[ks], dst[kd], dst_n[kd]
    if len(src) < 20 or len(dst) < 20:
        return Alignment(Pose2(0.0, 0.0, 0.0), math.inf, 0, len(src), False)
    pose, rms, n_in = _icp(src - c, cKDTree(dst - c), dst_n, dst - c, np.zeros(3), cfg)
    w, v = np.linalg.eigh(dst_n.T @ dst_n)
    if w[0] < min_constraint * w[1]:  # degenerate: keep only the move across the lines
        strong = v[:, 1]
        pose = np.array([*((pose[:2] @ strong) * strong), 0.0])
    # back from centre-relative coordinates: p' = R (p - c) + t + c
    th = float(pose[2])
    R = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    t = pose[:2] + c - R @ c
    moved = float(np.hypot(*(R @ c + t - c)))
    ok = n_in >= cfg.min_inlier_share * len(src) and moved <= max_correction and abs(th) < math.radians(2.0)
    return Alignment(Pose2(float(t[0]), float(t[1]), th), rms, n_in, len(src), ok)


def transform_xy(pose: Pose2, pts: np.ndarray) -> np.ndarray:
    """(N,2) or (N,3) points through ``pose`` (z kept)."""
    pts = np.asarray(pts, float)
    if len(pts) == 0:
        return pts.copy()
    out = pts.copy()
    out[:, :2] = pose.transform_points(pts[:, :2])
    return out


# ------------------------------------------------------------------------------------------ spots
def match_spots(
    reference: Sequence[np.ndarray],
    polygons: Sequence[np.ndarray],
    min_iou: float = 0.5,
    pose: Pose2 | None = None,
) -> list[tuple[int, int, float]]:
    """One-to-one greedy matching of spot polygons (K,2) [m], highest IoU first, pairs with IoU >=
    ``min_iou``: sorted (i_reference, j_polygon, IoU); ``polygons`` moved by ``pose`` first (a patrol's
    spots into the reference patrol's frame). Detected against ground-truth spots in scoring, and
    one patrol's spots against the reference spots in the multi-patrol inspection."""
    from shapely import STRtree
    from shapely.geometry import Polygon

    ref = [Polygon(np.asarray(p, float)) for p in reference]
    mov = [Polygon(transform_xy(pose, p) if pose is not None else np.asarray(p, float)) for p in polygons]
    if not ref or not mov:
        return []
    tree = STRtree(mov)
    cands = []
    for i, a in enumerate(ref):
        for j in map(int, tree.query(a)):
            inter = a.intersection(mov[j]).area
            union = a.area + mov[j].area - inter
            iou = inter / union if union > 0 else 0.0
            if iou >= min_iou:
                cands.append((-iou, i, j))
    used_i, used_j, out = set(), set(), []
    for neg, i, j in sorted(cands):
        if i in used_i or j in used_j:
            continue
        used_i.add(i)
        used_j.add(j)
        out.append((i, j, -neg))
    return sorted(out)


# ------------------------------------------------------------------------------------------ vehicles
@dataclass(frozen=True)
class CompareConfig:
    threshold: float = 0.1  # [m] mean nearest-point distance: same vehicle below (the paper's 0.1 m)
    min_points: int = 30  # fewer on either side: unknown
    size_tol: float = 0.25  # [m] extent along/across the stall and height may differ this much
    shift_tol: float = 0.12  # [m] the points' bounds across the stall may move this much (a re-park sideways
    # slides the face the laser sees along itself: the nearest-point distance hardly changes, its ends do)
    trim: float = 0.9  # share of nearest distances kept (drops stray returns)
    min_depth_seen: float = 4.0  # [m] depths into the stall are compared only when both views saw this
    # much of the vehicle's side: a neighbour leaving or arriving uncovers or hides it (1.7 m vs 4.8 m of
    # the same car in two patrols of patrols_day), while its face, width and height stay in view


@dataclass(frozen=True)
class Comparison:
    """``verdict`` same | different | unknown; ``mean_distance`` [m] (NaN if unknown); ``size_delta``
    [m] the largest extent difference; ``n_before``/``n_after`` point counts; ``reason`` in words."""

    verdict: str
    mean_distance: float
    size_delta: float
    n_before: int
    n_after: int
    reason: str


def _bounds(pts: np.ndarray, axis: np.ndarray | None) -> np.ndarray:
    """Robust (lo, hi) [m] of the points across ``axis`` (the stall's lateral direction)."""
    a = np.array([1.0, 0.0]) if axis is None else np.asarray(axis, float) / np.linalg.norm(axis)
    v = pts[:, :2] @ np.array([-a[1], a[0]])
    return np.array([np.percentile(v, 3), np.percentile(v, 97)])


def _extent(pts: np.ndarray, axis: np.ndarray | None) -> np.ndarray:
    """Robust extents [m]: along ``axis``, across it, and (with z) the top height."""
    xy = pts[:, :2]
    if axis is None:
        axis = np.array([1.0, 0.0])
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    n = np.array([-a[1], a[0]])
    u, v = xy @ a, xy @ n
    ext = [np.percentile(u, 97) - np.percentile(u, 3), np.percentile(v, 97) - np.percentile(v, 3)]
    if pts.shape[1] > 2:
        ext.append(np.percentile(pts[:, 2], 97))
    return np.array(ext)


def mean_nearest_distance(a: np.ndarray, b: np.ndarray, trim: float = 1.0) -> float:
    """Mean nearest-point distance [m] between clouds (N,d) and (M,d): the smaller of the two directions
    (each the mean of its ``trim`` share of smallest distances). A patrol may see more of the same
    vehicle than the one before (a neighbour left and uncovered its side): the extra points have no
    counterpart, but the points seen in both patrols match, so the direction from the lesser view
    into the fuller one measures the change."""

    def one(p, q):
        d, _ = cKDTree(q).query(p)
        d = np.sort(d)[: max(1, int(round(trim * len(d))))]
        return float(d.mean())

    return min(one(a, b), one(b, a))


def compare_vehicles(
    before: np.ndarray,
    after: np.ndarray,
    axis: np.ndarray | None = None,
    cfg: CompareConfig = CompareConfig(),
) -> Comparison:
    """Is the vehicle seen ``after`` (points aligned into the ``before`` frame) the one seen ``before``?"""
    before, after = np.asarray(before, float), np.asarray(after, float)
    nb, na = len(before), len(after)
    if nb < cfg.min_points or na < cfg.min_points:
        return Comparison(
            "unknown",
            math.nan,
            math.nan,
            nb,
            na,
            f"too few points ({nb} before, {na} after; need {cfg.min_points})",
        )
    dim = min(before.shape[1], after.shape[1])
    dist = mean_nearest_distance(before[:, :dim], after[:, :dim], cfg.trim)
    eb, ea = _extent(before[:, :dim], axis), _extent(after[:, :dim], axis)
    delta = np.abs(eb - ea)
    if min(eb[0], ea[0]) < cfg.min_depth_seen:
        delta[0] = 0.0  # one view saw the face only: depths are not comparable
    size = float(delta.max())
    if size > cfg.size_tol:
        return Comparison("different", dist, size, nb, na, f"size differs by {size:.2f} m")
    shift = float(np.abs(_bounds(before, axis) - _bounds(after, axis)).max())
    if shift > cfg.shift_tol:
        return Comparison("different", dist, size, nb, na, f"moved {shift:.2f} m across the stall")
    if dist < cfg.threshold:
        return Comparison("same", dist, size, nb, na, f"mean distance {dist:.3f} m < {cfg.threshold} m")
    return Comparison("different", dist, size, nb, na, f"mean distance {dist:.3f} m >= {cfg.threshold} m")


# ------------------------------------------------------------------------------------------ history
@dataclass(frozen=True)
class SpotObservation:
    """One spot in one patrol: ``occupied``; the vehicle's points (K,2|3) [m] and, where a footprint
    tracker saw it, its footprint corners (4,2) [m], both in the reference frame."""

    occupied: bool
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    footprint: np.ndarray | None = None
    points_vs_before: np.ndarray | None = None
    """the points once more, locally refined onto the patrol before (None: use ``points``)"""


def compare_footprints(
    before: np.ndarray, after: np.ndarray, center_tol: float = 0.3, size_tol: float = 0.3
) -> Comparison:
    """The fallback when the points cannot tell: two footprint boxes (4,2) [m] are the same vehicle when
    their centres lie within ``center_tol`` and their side lengths within ``size_tol``. Footprints from
    cameras are decimetre-accurate, so a same-model re-park by less than ``center_tol`` is missed."""

    def dims(c):
        c = np.asarray(c, float)
        sides = np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1)
        return np.sort([sides[0], sides[1]])

    d = float(np.linalg.norm(np.mean(before, axis=0) - np.mean(after, axis=0)))
    size = float(np.abs(dims(before) - dims(after)).max())
    same = d < center_tol and size < size_tol
    return Comparison(
        "same" if same else "different",
        d,
        size,
        4,
        4,
        f"footprints: centres {d:.2f} m apart, sizes differ by {size:.2f} m (points too few)",
    )


def spot_histories(
    observations: Sequence[Sequence[SpotObservation]],
    axes: Sequence[np.ndarray | None] | None = None,
    cfg: CompareConfig = CompareConfig(),
    unknown_as: str = "continuing",
) -> tuple[list[list[str]], list[list[Comparison | None]]]:
    """States [spot][patrol] and comparisons [spot][patrol] (None where nothing was compared) from
    ``observations[patrol][spot]``. Occupied after occupied is ``continuing`` when the comparison says
    same, ``occupied`` when it says different; when the points cannot tell, the footprints decide
    (:func:`compare_footprints`), and without them ``unknown_as``."""
    n_p = len(observations)
    n_s = len(observations[0]) if n_p else 0
    states = [["empty"] * n_p for _ in range(n_s)]
    comps: list[list[Comparison | None]] = [[None] * n_p for _ in range(n_s)]
    for s in range(n_s):
        axis = None if axes is None else axes[s]
        for k in range(n_p):
            o = observations[k][s]
            if not o.occupied:
                continue
            if k == 0 or not observations[k - 1][s].occupied:
                states[s][k] = "occupied"
                continue
            prev = observations[k - 1][s]
            c = compare_vehicles(
                prev.points, o.points if o.points_vs_before is None else o.points_vs_before, axis, cfg
            )
            if c.verdict == "unknown" and prev.footprint is not None and o.footprint is not None:
                c = compare_footprints(prev.footprint, o.footprint)
            comps[s][k] = c
            states[s][k] = {"same": "continuing", "different": "occupied"}.get(c.verdict, unknown_as)
    return states, comps


@dataclass(frozen=True)
class Violation:
    """Long-term parking: spot ``index``, first patrol the vehicle was seen, the patrol that flagged it,
    patrols seen in a row, parked duration [s] (first to flagging patrol)."""

    spot: int
    since_patrol: int
    flagged_patrol: int
    patrols: int
    duration_s: float


def long_term(
    states: Sequence[Sequence[str]],
    times_s: Sequence[float],
    max_patrols: int,
    max_duration_s: float | None = None,
) -> list[Violation]:
    """One violation per stay (occupied, then continuing…) seen in ``max_patrols`` patrols or more, or
    longer than ``max_duration_s``; flagged at the first patrol that crosses the limit."""
    out = []
    for s, row in enumerate(states):
        k = 0
        while k < len(row):
            if row[k] == "empty":
                k += 1
                continue
            j = k
            while j + 1 < len(row) and row[j + 1] == "continuing":
                j += 1
            for m in range(k, j + 1):
                dur = times_s[m] - times_s[k]
                if m - k + 1 >= max_patrols or (max_duration_s is not None and dur > max_duration_s):
                    out.append(Violation(s, k, m, j - k + 1, float(times_s[j] - times_s[k])))
                    break
            k = j + 1
    return out


def state_accuracy(predicted: dict[str, Sequence[str]], truth: dict[str, Sequence[str]]) -> dict:
    """Share of (spot, patrol) states equal to the truth, overall and per true state, with counts."""
    n = hit = 0
    per: dict[str, list[int]] = {}
    confusion: dict[str, dict[str, int]] = {}
    for sid, row in predicted.items():
        if sid not in truth:
            continue
        for p, t in zip(row, truth[sid]):
            n += 1
            hit += p == t
            per.setdefault(t, [0, 0])
            per[t][0] += p == t
            per[t][1] += 1
            confusion.setdefault(t, {}).setdefault(p, 0)
            confusion[t][p] += 1
    return {
        "accuracy": hit / n if n else math.nan,
        "n": n,
        "per_state": {k: v[0] / v[1] for k, v in per.items()},
        "confusion": confusion,
    }
