"""Pose-based line clustering: group the PPHT fragments of one painted line by pose
similarity and fit one ``LineSegment`` per group, in ``base_link``.

Pose-similarity metrics between two fragments a, b (each a pair of endpoints [m]):

- angle difference ``d_theta`` [rad] in [0, pi/2] between the undirected directions;
- perpendicular offset ``d_perp`` [m]: lateral distance, across the pair's common direction
  (length-weighted mean of the two undirected directions, averaged as doubled angles), between the two
  fragments where they come closest along it: at the middle of their overlap, or at their facing ends
  across a gap (so two slightly tilted fragments do not look aligned just because their midpoints are);
- longitudinal gap ``gap`` [m]: distance between the two fragments' intervals projected on the common
  direction; negative values are overlaps.

Two fragments are *similar* if ``d_theta <= max_angle + atan(max_offset / L_short)`` (a fragment of
length L lying in a band max_offset wide can tilt that much; L_short is the shorter one),
``d_perp <= max_offset`` and ``gap <= max_gap``, where max_offset is larger for two fragments on the same
connected paint component of the BEV mask than for fragments of separate blobs (see ``ClusterConfig``).
Clusters are the connected components of the similarity graph (union-find), so they do not depend on the
order of the input; fragments are also put in a canonical order and orientation first, so that the fitted
numbers are bit-identical for any permutation or flipping of the input.

A second pass merges a cluster into another when all its fragment endpoints lie inside the other's painted
band (a PPHT diagonal across a wide stripe at a larger angle, say).

Fit of a cluster: the length-weighted principal axis of its fragments is the centre line; the extreme
projections of the fragment endpoints on it, pushed out by half a pixel (PPHT ends on the last paint
pixel's centre), are the segment's endpoints; width = the spread of their
perpendicular offsets + one BEV pixel (``pixel_size``), because PPHT fragments of a w-wide line run along
pixel centres from -(w - px)/2 to +(w - px)/2. (A minimum-area-rectangle fit was tried: it follows the
noisiest edge pixels and doubled the p95 endpoint error on the test scenes.)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from perception.types import LineSegment


@dataclass(frozen=True)
class ClusterConfig:
    """max_angle_deg [deg], max_offset [m], max_gap [m]: similarity thresholds (see module docstring);
    pixel_size: BEV resolution added to the offset spread for the width [m];
    min_length: shortest output line [m]; min_support: fewest fragments per output line [-];
    snap_junctions: end lines that run into a crossing line's paint at the centre-line intersection
    (``snap_junctions()``), for crossings of at least junction_angle_deg [deg]; max_width [m]: a cluster
    whose fit is wider is two lines meeting at a small angle and is split by direction.

    ``max_offset_connected`` [m] applies instead of ``max_offset`` to two fragments on the same connected
    paint component (``components``): the fragments of one w-wide line run along pixel centres across
    the paint, up to w - px apart (0.08 m for 0.1 m at 0.02 m/px, more with ragged edges), while the
    fragments of two lines with a 0.1 m gap lie on different components and need ``max_offset``."""

    max_angle_deg: float = 5.0
    max_offset: float = 0.06
    max_offset_connected: float = 0.15
    max_gap: float = 0.3
    pixel_size: float = 0.02
    min_length: float = 0.2
    min_support: int = 1
    snap_junctions: bool = True
    junction_angle_deg: float = 30.0
    max_width: float = 0.3


def canonical_fragments(fragments: np.ndarray, return_order: bool = False):
    """(N,2,2) fragments [m] with zero-length ones dropped, each oriented with direction angle in
    (-pi/2, pi/2] and the set sorted lexicographically by (x0, y0, x1, y1). With ``return_order`` also the
    indices into the input of the rows returned."""
    f = np.asarray(fragments, dtype=np.float64).reshape(-1, 2, 2)
    d = f[:, 1] - f[:, 0]
    keep = np.flatnonzero(np.hypot(d[:, 0], d[:, 1]) > 1e-9)
    f = f[keep].copy()
    d = f[:, 1] - f[:, 0]
    flip = (d[:, 0] < 0) | ((d[:, 0] == 0) & (d[:, 1] < 0))
    f[flip] = f[flip][:, ::-1]
    flat = f.reshape(-1, 4)
    order = np.lexsort((flat[:, 3], flat[:, 2], flat[:, 1], flat[:, 0]))
    return (f[order], keep[order]) if return_order else f[order]


def _lateral_at(t0, t1, s0, s1, t):
    """Lateral coordinate of the fragment (t0, s0)-(t1, s1) at longitudinal t, clamped to its extent."""
    span = t1 - t0
    w = np.clip((t - t0) / np.where(np.abs(span) > 1e-12, span, 1.0), 0.0, 1.0)
    return s0 + w * (s1 - s0)


def pairwise_metrics(fragments: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(d_theta [rad], d_perp [m], gap [m]) as (N,N) matrices for (N,2,2) fragments."""
    f = np.asarray(fragments, dtype=np.float64).reshape(-1, 2, 2)
    d = f[:, 1] - f[:, 0]
    length = np.hypot(d[:, 0], d[:, 1])
    theta = np.arctan2(d[:, 1], d[:, 0])
    two = 2.0 * theta
    dth = np.abs(np.angle(np.exp(1j * (two[:, None] - two[None, :])))) / 2.0
    # common direction: length-weighted doubled-angle mean
    sx = length[:, None] * np.cos(two)[:, None] + length[None, :] * np.cos(two)[None, :]
    sy = length[:, None] * np.sin(two)[:, None] + length[None, :] * np.sin(two)[None, :]
    phi = 0.5 * np.arctan2(sy, sx)
    ux, uy = np.cos(phi), np.sin(phi)
    # intervals of each fragment on the common direction, and lateral positions of its ends
    nx, ny = -uy, ux
    p0, p1 = f[:, 0], f[:, 1]
    a0, a1 = ux * p0[:, None, 0] + uy * p0[:, None, 1], ux * p1[:, None, 0] + uy * p1[:, None, 1]
    b0, b1 = ux * p0[None, :, 0] + uy * p0[None, :, 1], ux * p1[None, :, 0] + uy * p1[None, :, 1]
    sa0, sa1 = nx * p0[:, None, 0] + ny * p0[:, None, 1], nx * p1[:, None, 0] + ny * p1[:, None, 1]
    sb0, sb1 = nx * p0[None, :, 0] + ny * p0[None, :, 1], nx * p1[None, :, 0] + ny * p1[None, :, 1]
    a_lo, a_hi = np.minimum(a0, a1), np.maximum(a0, a1)
    b_lo, b_hi = np.minimum(b0, b1), np.maximum(b0, b1)
    lo, hi = np.maximum(a_lo, b_lo), np.minimum(a_hi, b_hi)
    gap = lo - hi
    # lateral offset where the two come closest along the line: the middle of their overlap, or each
    # one's end facing the other across a gap
    tm = 0.5 * (lo + hi)

    perp = np.abs(_lateral_at(a0, a1, sa0, sa1, tm) - _lateral_at(b0, b1, sb0, sb1, tm))
    return dth, perp, gap


def _components(adj: np.ndarray) -> np.ndarray:
    """Label (N,) of the connected components of a symmetric boolean adjacency matrix: each node gets the
    smallest index in its component (min-label propagation, vectorised; converges in <= diameter steps)."""
    n = len(adj)
    labels = np.arange(n)
    adj = adj | np.eye(n, dtype=bool)
    while True:
        new = np.where(adj, labels[None, :], n).min(axis=1)
        new = new[new]  # pointer jumping: follow the label's own label
        if np.array_equal(new, labels):
            return labels
        labels = new


def _principal_axis(f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(centre (2,), unit axis (2,) with a canonical sign) of (K,2,2) fragments as uniform mass along
    their length (exact second moments: a segment with direction d adds d d^T / 12 about its midpoint)."""
    d = f[:, 1] - f[:, 0]
    length = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)
    mid = f.mean(axis=1)
    wsum = length.sum()
    c = (length[:, None] * mid).sum(axis=0) / wsum
    dm = mid - c
    second = d[:, :, None] * d[:, None, :] / 12.0 + dm[:, :, None] * dm[:, None, :]
    cov = (length[:, None, None] * second).sum(axis=0)
    w, v = np.linalg.eigh(cov / wsum)
    u = v[:, int(np.argmax(w))]
    if u[0] < 0 or (u[0] == 0 and u[1] < 0):
        u = -u
    return c, u


def fit_line(fragments: np.ndarray, config: ClusterConfig = ClusterConfig()) -> LineSegment:
    """One centre-line ``LineSegment`` (base_link) fitted to a cluster of (K,2,2) fragments [m].

    The centre line is the principal axis of the fragments taken as uniform mass along their length, so
    longer fragments weigh more; endpoints are the extreme projections of the fragment endpoints on it,
    pushed out by half a pixel; width is the spread of their perpendicular offsets + one pixel.
    """
    f = np.asarray(fragments, dtype=np.float64).reshape(-1, 2, 2)
    c, u = _principal_axis(f)
    ends = f.reshape(-1, 2) - c
    t = ends @ u
    s = ends @ np.array([-u[1], u[0]])
    half = 0.5 * config.pixel_size  # PPHT ends on the last pixel centre, the paint half a pixel further
    p0, p1 = c + (t.min() - half) * u, c + (t.max() + half) * u
    width = float(s.max() - s.min() + config.pixel_size)
    return LineSegment((float(p0[0]), float(p0[1])), (float(p1[0]), float(p1[1])), width, len(f), "base_link")


def _containment(groups: list[np.ndarray], fits: list[LineSegment], config: ClusterConfig) -> np.ndarray:
    """(K,K) symmetric: does one cluster lie wholly inside the other's painted band? A cluster j is inside
    the band of a cluster i at least as long if all its fragment endpoints are within width/2 + one pixel
    of i's centre line and within max_gap of i's ends."""
    k = len(groups)
    ends = np.concatenate([g.reshape(-1, 2) for g in groups])
    gid = np.repeat(np.arange(k), [2 * len(g) for g in groups])
    lengths = np.array([fs.length for fs in fits])
    contain = np.zeros((k, k), dtype=bool)
    for i, fs in enumerate(fits):
        a = np.asarray(fs.p0)
        u = (np.asarray(fs.p1) - a) / max(fs.length, 1e-9)
        e = ends - a
        t, s = e @ u, np.abs(e @ np.array([-u[1], u[0]]))
        outside = s > fs.width / 2.0 + config.pixel_size
        outside |= (t < -config.max_gap) | (t > fs.length + config.max_gap)
        inside = np.bincount(gid[outside], minlength=k) == 0
        inside &= lengths <= lengths[i]
        inside[i] = False
        contain[i] |= inside
        contain[:, i] |= inside
    return contain


def snap_junctions(segments: list[LineSegment], config: ClusterConfig = ClusterConfig()) -> list[LineSegment]:
    """End lines that run into another line's paint at their centre-line intersection.

    PPHT follows a stall line through the paint of the aisle line it meets, so its fitted end lies on the
    far edge of that line; painted layouts (and the sim's ground truth) join lines at their centre lines.
    An endpoint of A inside the band (+ 2 px) of a line B crossing at >= ``junction_angle_deg`` moves to the
    intersection of the two centre lines (by at most B's width). All tests use the unsnapped input, so the
    result does not depend on the order of ``segments``.
    """
    if len(segments) < 2:
        return list(segments)
    p0 = np.array([sg.p0 for sg in segments], dtype=np.float64)
    p1 = np.array([sg.p1 for sg in segments], dtype=np.float64)
    length = np.maximum(np.hypot(*(p1 - p0).T), 1e-9)
    u = (p1 - p0) / length[:, None]
    nrm = np.column_stack((-u[:, 1], u[:, 0]))
    width = np.array([sg.width for sg in segments])
    tol = 2.0 * config.pixel_size  # PPHT may run a pixel or two past ragged paint edges
    sin_min = np.sin(np.radians(config.junction_angle_deg))
    cross = np.abs(u[:, None, 0] * u[None, :, 1] - u[:, None, 1] * u[None, :, 0])  # (A, B)
    out = []
    for i, sg in enumerate(segments):
        new = [p0[i].copy(), p1[i].copy()]
        for k, e in enumerate((p0[i], p1[i])):
            d = e - p0  # (B, 2): the endpoint relative to every B's start
            t, s_ = (d * u).sum(axis=1), (d * nrm).sum(axis=1)
            inside = (np.abs(s_) <= width / 2 + tol) & (t >= -tol) & (t <= length + tol)
            inside &= cross[i] >= sin_min
            inside[i] = False
            if not inside.any():
                continue
            # intersection of A's line (e + x u_A) with B's centre line: s_ + x (u_A . n_B) = 0
            x = -s_[inside] / (nrm[inside] @ u[i])
            x = x[np.abs(x) <= width[inside]]
            if len(x):
                new[k] = e + x[np.argmin(np.abs(x))] * u[i]
        out.append(
            LineSegment(
                (float(new[0][0]), float(new[0][1])),
                (float(new[1][0]), float(new[1][1])),
                sg.width,
                sg.support,
                sg.frame,
            )
        )
    return out


def _straight_parts(members: np.ndarray, seg: LineSegment, config: ClusterConfig) -> list[LineSegment]:
    """``seg`` fitted to ``members``, or, when the fragments bend (two lines meeting at a small angle,
    chained by fragments across their junction, fit wider than ``max_width``), the fits of the two
    directions they split into at the widest gap in their angles (recursively)."""
    if seg.width <= config.max_width or len(members) < 2:
        return [seg]
    d = members[:, 1] - members[:, 0]
    ang = np.arctan2(d[:, 1], d[:, 0])
    ref = 2.0 * np.arctan2(seg.p1[1] - seg.p0[1], seg.p1[0] - seg.p0[0])
    rel = np.angle(np.exp(1j * (2.0 * ang - ref))) / 2.0  # about the fit's direction, in (-π/2, π/2]
    order = np.argsort(rel)
    gaps = np.diff(rel[order])
    if not len(gaps) or gaps.max() < np.radians(config.max_angle_deg) / 2:
        return [seg]
    k = int(np.argmax(gaps)) + 1
    out = []
    for part in (members[order[:k]], members[order[k:]]):
        if len(part) >= config.min_support:
            fit = fit_line(part, config)
            out += _straight_parts(part, fit, config) if fit.width < seg.width else [fit]
    return out


def cluster_fragments(
    fragments: np.ndarray, config: ClusterConfig = ClusterConfig(), components: np.ndarray | None = None
) -> list[LineSegment]:
    """One ``LineSegment`` per painted line from (N,2,2) PPHT fragments [m] in ``base_link``.

    ``components``: optional (N,) connected-component label of each fragment in the BEV mask (0 = unknown,
    see ``perception.lines.fragment_components``); fragments sharing a label > 0 may be up to
    ``max_offset_connected`` apart, all others ``max_offset``.

    Output is sorted by (p0.x, p0.y); lines shorter than ``min_length`` or with fewer than ``min_support``
    fragments are dropped. The result does not depend on the order or orientation of the input fragments.
    """
    f, order = canonical_fragments(fragments, return_order=True)
    if len(f) == 0:
        return []
    comp = np.zeros(len(f), dtype=np.int64) if components is None else np.asarray(components, np.int64)[order]
    same = (comp[:, None] == comp[None, :]) & (comp[:, None] > 0)
    max_off = np.where(same, config.max_offset_connected, config.max_offset)
    dth, perp, gap = pairwise_metrics(f)
    d = f[:, 1] - f[:, 0]
    length = np.hypot(d[:, 0], d[:, 1])
    # a fragment of length L inside a band max_offset wide can tilt by up to atan(max_offset / L)
    tol = np.radians(config.max_angle_deg) + np.arctan2(max_off, np.minimum(length[:, None], length[None, :]))
    similar = (dth <= tol) & (perp <= max_off) & (gap <= config.max_gap)
    labels = _components(similar)
    # second pass: a cluster lying wholly inside another's painted band (a PPHT diagonal across a wide
    # stripe, a short edge fragment) belongs to it
    ids = np.unique(labels)
    groups = [f[labels == k] for k in ids]
    fits = [fit_line(g, config) for g in groups]
    merged = _components(_containment(groups, fits, config))
    out = []
    for lab in np.unique(merged):
        idx = np.flatnonzero(merged == lab)
        members = np.concatenate([groups[k] for k in idx])
        if len(members) < config.min_support:
            continue
        seg = fits[int(idx[0])] if len(idx) == 1 else fit_line(members, config)
        for part in _straight_parts(members, seg, config):
            if part.length >= config.min_length:
                out.append(part)
    out.sort(key=lambda s: (s.p0[0], s.p0[1], s.p1[0], s.p1[1]))
    return snap_junctions(out, config) if config.snap_junctions else out
