"""Parking-spot detection from the mapped line geometry only (the parking types of
Nebiker et al., Remote Sens. 2021).

The detector is re-run from scratch on the whole line map each call, so it follows the map as it
grows. The method, one step per function:

1. ``_prepare``: join collinear pieces of worn lines (gaps up to 1.5 m); drop tiny fragments; fuse
   double (hairpin) lines, i.e. two near-parallel lines
   0.15–0.7 m apart that overlap, into their centre line.
1b. ``_complete_rows``: a separator seen only in part (cars hide it from every view, as in the
   vertical LRF's guideline map) between two neighbours a stall width away that are of one length is
   extended to their mean extent (its spots get 0.85× confidence).
2. ``_neighbours``/``_pair_spots``: every line's nearest near-parallel neighbour of similar length
   (or of twice a stall depth beside one stall depth: a separator running on through a back-to-back
   row, or a parallel tick beside a line that runs on through the edge line the tick ends at: a square
   row's outermost separator painted on as the next parallel row's end tick) on either side that
   overlaps it along its direction (passing over stray lines that bound nothing, and lines seen on a
   car that have no neighbour a stall width away). A neighbour at a stall width (2.2–3.2 m) is a
   separator pair of perpendicular or angled stalls; one at a parallel-stall length (5.8–7.8 m) is a
   pair of parallel-stall ticks.
3. ``_sections``: the pair is cut where a crossing line (an end line, curb/edge line, or the shared
   middle line of a double row) meets both of its lines (or passes up to 0.6 m beyond a line's end:
   paint worn where the lines meet); cuts close to the lines' ends close them, cuts inside split
   them. Every section of plausible depth is a spot: a quadrilateral with corners on the two lines
   (a rectangle for perpendicular stalls, a parallelogram whose short sides run along the aisle for
   angled ones). A section of twice the plausible depth with no middle line
   is split in half (back-to-back rows whose middle line is missing; parallel ticks too). Parallel
   stalls need an edge line closing their ticks, or ticks that are half of such a split pair or whose
   ends line up (a row of bare ticks). A crossing line seen in two
   collinear pieces, one on each line of the pair (the edge line behind parked cars; collinear as
   judged on the longer piece's line), closes it too;
   a line that runs on past a plausible depth at an open end is clipped to its partner's depth, and
   one that stops short at the open end of a section closed at the other (seen over at least half its
   partner's depth) is extended to it (both with confidence × 0.9); a pair
   two stall widths apart in a row (one line has a neighbour a stall width away), closed by a crossing
   line, or, in a row of bare separators, two of the row's pitches wide with its ends lined up, is two
   stalls whose shared separator was never seen (split halfway, confidence × 0.7).
4. type: from the spacing and from the angle between the lines and the entrance side (measured at a
   crossing line where there is one), then per row (``_type_rows``): ≈90° (within 4°)
   perpendicular, 25–85° angled (stall_width apart across the lines, deeper along them by a car's
   width over tan θ); ticks a parallel-stall length apart are parallel; entrance: the open (uncrossed)
   side, the outer end of a back-to-back pair split in half, else the side with no markings beyond.
5. ``_extend_rows``: where a row's last separator has stalls on one side only and the back line
   runs on by one pitch (an angled row's: by a pitch plus the separators' lean at the end they lean
   away from), a virtual separator closes the outermost stall (rows whose end separators are not
   painted); steps 2–4 are re-run with it (its spots get 0.85× confidence). Not for a square row where
   that overhang bounds an angled stall across the line. A separator that bounds no stall (a row of
   two, its outer separators unpainted) gets one on each side where the back line runs on past it by
   one and the same pitch on both (the lean added on the side it leans away from) and its entrance end
   is open.
6. ``_retype_clusters``: runs of at most two perpendicular stalls whose outer line has a same-length
   neighbour a cluster gap (0.3–2.1 m) away are outlined 2×2 clusters, as is a block of four stalls
   on its own (two wide, two deep, separators through both rows); ``_clusters`` finds the
   unoutlined kind, four spots around a cross of two lines that bound no pair: a long line (two
   stall depths) crossed at its middle by a short one (two stall widths), and the parallel stalls of
   rows whose end ticks are not painted: a tick crossing (or meeting) an edge line that runs on a
   stall length each way; a cross that fits both is the kind its stalls are more typical of.
7. overlapping detections are suppressed, higher confidence first.

Why rules over pairs of lines, with rows as the unit of typing, rather than a fitted row model. A row
model (a direction, a pitch, an entrance and a back line per row, stall hypotheses scored by the paint
and cars that support them) would say the same things as the rules above where a row is long and
fully painted, but it needs a row to fit: many stalls are the only stall of their kind around (a lone
2×2 cluster, a two-stall parallel bay, the end of a row whose separator is not painted), and a model
fitted to two lines has nothing to average. So each stall is still found from its own bounding lines,
and what the row knows is added where it matters: the type (``_type_rows``: a row's stalls share one
angle, that of the straighter of the row's two edges, a line fitted through all its separators' ends
on that side, else the median of its stalls' angles; so an 80° row is angled and a square row with
ragged line ends is perpendicular), partly seen separators completed from their neighbours
(``_complete_rows``), unpainted end stalls inferred from the row's pitch (``_extend_rows``), and the
2×2 cluster judged by the run of stalls it belongs to (``_retype_clusters``). Each rule is a statement
about lot geometry (stall sizes, a car's width in an angled stall's lean, crossing angles), not about
one layout.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np
from shapely import STRtree
from shapely.geometry import Point, Polygon

from mapping.graph import components
from perception.geometry import ccw
from perception.types import LineSegment

SPOT_TYPES = ("perpendicular", "angled", "parallel", "cluster2x2")


@dataclass(frozen=True)
class SpotConfig:
    """Plausible geometry of stalls and lines [m] / [deg]."""

    min_line_length: float = 0.8
    join_gap: float = 1.5  # collinear pieces of a worn line this far apart are joined
    join_angle_deg: float = 10.0  # loose: the shorter piece's ends must lie within join_offset
    join_offset: float = 0.12
    parallel_tol_deg: float = 6.0
    double_line_gap: tuple[float, float] = (0.15, 0.7)
    stall_width: tuple[float, float] = (2.2, 3.2)  # perpendicular spacing of separators
    stall_depth: tuple[float, float] = (3.5, 8.5)  # separator length per stall (along the line)
    parallel_length: tuple[float, float] = (5.8, 7.8)  # spacing of parallel-stall ticks
    parallel_depth: tuple[float, float] = (1.5, 3.4)  # tick length
    min_overlap_frac: float = 0.3
    min_neighbour_ratio: float = 0.6  # lines whose lengths differ more are not neighbours
    cross_tol: float = 0.35  # how far a crossing line may miss a line's extent
    end_snap: float = 0.8  # a cut this close to the lines' ends closes them
    depth_mismatch: float = 1.2  # largest difference of the two sides of a section
    end_reach: float = 0.6  # a crossing line this far past a pair line's end still closes it (paint
    # worn or hidden where the lines meet); the crossing line itself must reach within cross_tol
    short_frac: float = 0.5  # a separator seen over at least this fraction of its partner's depth is
    # extended to it at an open end, where the other end is closed
    perpendicular_tol_deg: float = 15.0  # a crossing line this close to square is square to the lines
    angled_range_deg: tuple[float, float] = (25.0, 85.0)  # separators to entrance side of an angled stall
    tick_align: float = 0.3  # [m] two parallel-stall ticks with no edge line bound a stall if their
    # ends line up this well
    row_square_tol_deg: float = 4.0  # a row whose stalls' mean angle is this close to 90° is perpendicular
    row_edge_rms: float = 0.1  # [m] a row's edge through its separators' ends is straight within this RMS
    lean_width: float = 1.5  # [m] an angled stall at θ is deeper along its lines by this / tan θ
    cluster_width_arm: tuple[float, float] = (2.0, 3.4)
    cluster_depth_arm: tuple[float, float] = (3.5, 8.5)
    cluster_gap: tuple[float, float] = (0.3, 2.1)  # between the outer lines of neighbouring clusters
    typical_cluster: tuple[float, float] = (5.5, 2.7)  # [m] a cluster stall's depth and width
    typical_parallel: tuple[float, float] = (6.7, 2.5)  # [m] a parallel stall's length and depth
    row_extension_tol: float = 0.4  # closing line running on one pitch past a row's last line
    nms_iou: float = 0.3
    # two pieces of one crossing line (occluded between them by parked cars) close a pair when they are
    # this collinear: direction within collinear_angle_deg, the second piece within collinear_offset [m]
    # of the first one's line
    collinear_angle_deg: float = 4.0
    collinear_offset: float = 0.2
    row_extent_tol: float = 0.4  # row completion: the two neighbours' lengths agree this well
    row_min_frac: float = 0.3  # and the partly seen separator covers this much of their extent


@dataclass(frozen=True, eq=False)
class Spot:
    """A detected stall in ``map``: polygon (4,2) CCW [m]; type (one of SPOT_TYPES); entrance (2,2)
    [m], the polygon side vehicles enter through; confidence in [0, 1]."""

    polygon: np.ndarray
    type: str
    entrance: np.ndarray
    confidence: float
    lines: tuple[int, ...] = field(default=())  # indices of the prepared lines that bound it
    angle: float = 90.0  # [deg] between its separators and its entrance side, as measured

    def shape(self) -> Polygon:
        return Polygon(self.polygon)


@dataclass
class _Lines:
    p0: np.ndarray  # (n,2)
    p1: np.ndarray  # (n,2)
    virtual: np.ndarray | None = None  # (n,) inferred, not mapped

    def __post_init__(self) -> None:
        if self.virtual is None:
            self.virtual = np.zeros(len(self.p0), dtype=bool)

    @cached_property
    def d(self) -> np.ndarray:
        v = self.p1 - self.p0
        return v / np.linalg.norm(v, axis=1, keepdims=True)

    @cached_property
    def length(self) -> np.ndarray:
        return np.linalg.norm(self.p1 - self.p0, axis=1)

    @cached_property
    def mid(self) -> np.ndarray:
        return 0.5 * (self.p0 + self.p1)

    def __len__(self) -> int:
        return len(self.p0)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _interval(lines: _Lines, i: int, o: np.ndarray, d: np.ndarray) -> tuple[float, float]:
    t = np.array([(lines.p0[i] - o) @ d, (lines.p1[i] - o) @ d])
    return float(t.min()), float(t.max())


def _join_collinear(p0: np.ndarray, p1: np.ndarray, cfg: SpotConfig) -> tuple[np.ndarray, np.ndarray]:
    """Join collinear pieces of one worn line (gaps up to ``join_gap``; the shorter piece's ends within
    ``join_offset`` of the longer one's line) into one line each: direction
    the length-weighted doubled-angle mean, through the length-weighted centroid, extent the union of
    the pieces' projections."""
    n = len(p0)
    if n < 2:
        return p0, p1
    v = p1 - p0
    ln = np.maximum(np.linalg.norm(v, axis=1), 1e-12)
    d = v / ln[:, None]
    mid = 0.5 * (p0 + p1)
    cos_tol = np.cos(np.radians(cfg.join_angle_deg))
    edges: list[tuple[int, int]] = []
    for i in range(n):  # i is the reference line for every piece not longer than it
        nrm = np.array([-d[i, 1], d[i, 0]])
        ta, tb = (p0 - mid[i]) @ d[i], (p1 - mid[i]) @ d[i]
        gap = np.maximum(np.minimum(ta, tb) - ln[i] / 2, -ln[i] / 2 - np.maximum(ta, tb))
        shorter = (ln < ln[i]) | ((ln == ln[i]) & (np.arange(n) > i))
        ok = (
            shorter
            & (np.abs(d @ d[i]) >= cos_tol)
            & (np.abs((p0 - mid[i]) @ nrm) <= cfg.join_offset)
            & (np.abs((p1 - mid[i]) @ nrm) <= cfg.join_offset)
            & (gap <= cfg.join_gap)
        )
        edges += [(i, int(j)) for j in np.nonzero(ok)[0]]
    groups: dict[int, list[int]] = {}
    for i, label in enumerate(components(n, edges)):
        groups.setdefault(int(label), []).append(i)
    q0, q1 = [], []
    for idx in groups.values():
        if len(idx) == 1:
            q0.append(p0[idx[0]])
            q1.append(p1[idx[0]])
            continue
        w = ln[idx]
        th = 0.5 * np.arctan2(
            np.sum(w * np.sin(2 * np.arctan2(d[idx, 1], d[idx, 0]))),
            np.sum(w * np.cos(2 * np.arctan2(d[idx, 1], d[idx, 0]))),
        )
        u = np.array([np.cos(th), np.sin(th)])
        c = np.average(mid[idx], axis=0, weights=w)
        t = np.concatenate(((p0[idx] - c) @ u, (p1[idx] - c) @ u))
        q0.append(c + t.min() * u)
        q1.append(c + t.max() * u)
    return np.array(q0), np.array(q1)


def _prepare(segments: Sequence[LineSegment], cfg: SpotConfig) -> _Lines:
    """Arrays of the usable lines: worn pieces joined, tiny fragments dropped, double lines fused
    into their centre line."""
    p0 = np.array([s.p0 for s in segments], dtype=float).reshape(-1, 2)
    p1 = np.array([s.p1 for s in segments], dtype=float).reshape(-1, 2)
    good = np.linalg.norm(p1 - p0, axis=1) > 1e-9
    p0, p1 = _join_collinear(p0[good], p1[good], cfg)
    keep = np.linalg.norm(p1 - p0, axis=1) >= cfg.min_line_length
    return _fuse_doubles(_Lines(p0[keep], p1[keep]), cfg)


def _fuse_doubles(lines: _Lines, cfg: SpotConfig) -> _Lines:
    """Double (hairpin) lines, two near-parallel lines ``double_line_gap`` apart that overlap over most
    of their length, fused into their centre line."""
    n = len(lines)
    if n < 2:
        return lines
    d, mid, ln = lines.d, lines.mid, lines.length
    cos_tol = np.cos(np.radians(cfg.parallel_tol_deg))
    cand = []
    for i in range(n):
        cosd = np.abs(d @ d[i])
        nrm = np.array([-d[i, 1], d[i, 0]])
        off = np.abs((mid - mid[i]) @ nrm)
        for j in np.nonzero(
            (cosd >= cos_tol) & (off >= cfg.double_line_gap[0]) & (off <= cfg.double_line_gap[1])
        )[0]:
            if j <= i:
                continue
            a0, a1 = _interval(lines, i, mid[i], d[i])
            b0, b1 = _interval(lines, j, mid[i], d[i])
            ov = min(a1, b1) - max(a0, b0)
            if ov >= 0.6 * max(ln[i], ln[j]):  # a pair of equal lines side by side, not a stray fragment
                cand.append((off[j], i, j))
    used: set[int] = set()
    q0, q1 = [], []
    for _, i, j in sorted(cand):
        if i in used or j in used:
            continue
        used.update((i, j))
        di = d[i]
        dj = d[j] if d[j] @ di >= 0 else -d[j]
        dm = (ln[i] * di + ln[j] * dj) / np.linalg.norm(ln[i] * di + ln[j] * dj)
        c = 0.5 * (mid[i] + mid[j])
        t = np.array([(p - c) @ dm for p in (lines.p0[i], lines.p1[i], lines.p0[j], lines.p1[j])])
        q0.append(c + t.min() * dm)
        q1.append(c + t.max() * dm)
    if not used:
        return lines
    rest = [k for k in range(n) if k not in used]
    return _Lines(
        np.vstack([lines.p0[rest]] + ([np.array(q0)] if q0 else [])),
        np.vstack([lines.p1[rest]] + ([np.array(q1)] if q1 else [])),
        np.concatenate([lines.virtual[rest], np.zeros(len(q0), dtype=bool)]),
    )


def _complete_rows(lines: _Lines, cfg: SpotConfig) -> _Lines:
    """A separator seen only in part (a car hiding some of it from every view, as the LRF sees the
    rows) whose two neighbours a stall width away on either side are of one length (within
    ``row_extent_tol``) is extended to their mean extent, if it lies within it and covers at least
    ``row_min_frac`` of it; collinear pieces of it inside the extended line are dropped."""
    n = len(lines)
    if n < 3:
        return lines
    d, mid = lines.d, lines.mid
    cos_tol = np.cos(np.radians(cfg.parallel_tol_deg))
    p0, p1 = lines.p0.copy(), lines.p1.copy()
    extended = np.zeros(n, dtype=bool)
    for i in range(n):
        nrm = np.array([-d[i, 1], d[i, 0]])
        off = (mid - mid[i]) @ nrm
        par = (
            (np.abs(d @ d[i]) >= cos_tol)
            & (np.abs(off) >= cfg.stall_width[0])
            & (np.abs(off) <= cfg.stall_width[1])
        )
        a0, a1 = _interval(lines, i, mid[i], d[i])
        ext = []
        for side in (1, -1):
            best = None
            for j in np.nonzero(par & (np.sign(off) == side))[0]:
                b0, b1 = _interval(lines, j, mid[i], d[i])
                if min(a1, b1) - max(a0, b0) > 0 and (best is None or abs(off[j]) < best[0]):
                    best = (abs(off[j]), b0, b1)
            if best is None:
                break
            ext.append(best[1:])
        if len(ext) < 2:
            continue
        (l0, l1), (r0, r1) = ext
        if abs((l1 - l0) - (r1 - r0)) > cfg.row_extent_tol:
            continue  # not one row (in an angled row the neighbours' ends shift alike, the lengths agree)
        c0, c1 = 0.5 * (l0 + r0), 0.5 * (l1 + r1)
        if not (
            c0 - cfg.row_extent_tol <= a0 and a1 <= c1 + cfg.row_extent_tol
        ) or a1 - a0 < cfg.row_min_frac * (c1 - c0):
            continue
        if a1 - a0 >= (c1 - c0) - cfg.row_extent_tol:
            continue  # complete already
        p0[i], p1[i] = mid[i] + c0 * d[i], mid[i] + c1 * d[i]
        extended[i] = True
    if not extended.any():
        return lines
    out = _Lines(p0, p1, lines.virtual | extended)  # inferred in part: their spots rank lower
    drop = np.zeros(n, dtype=bool)
    for i in np.nonzero(extended)[0]:  # pieces of an extended line
        nrm = np.array([-out.d[i, 1], out.d[i, 0]])
        a0, a1 = _interval(out, i, out.mid[i], out.d[i])
        for j in range(n):
            if j == i or drop[j] or extended[j] or abs(out.d[j] @ out.d[i]) < cos_tol:
                continue
            if np.abs((np.array([out.p0[j], out.p1[j]]) - out.p0[i]) @ nrm).max() > cfg.collinear_offset:
                continue
            b0, b1 = _interval(out, j, out.mid[i], out.d[i])
            drop[j] = b0 >= a0 - cfg.row_extent_tol and b1 <= a1 + cfg.row_extent_tol
    keep = ~drop
    return _Lines(out.p0[keep], out.p1[keep], out.virtual[keep])


def _neighbours(lines: _Lines, cfg: SpotConfig, k: int = 3) -> dict[tuple[int, int], list[tuple[float, int]]]:
    """Per line and side (+1 left, -1 right): up to ``k`` overlapping near-parallel lines of similar
    length, nearest first, as (perpendicular distance [m], index)."""
    n = len(lines)
    d, mid, ln = lines.d, lines.mid, lines.length
    cos_tol = np.cos(np.radians(cfg.parallel_tol_deg))
    out: dict[tuple[int, int], list[tuple[float, int]]] = {}
    for i in range(n):
        nrm = np.array([-d[i, 1], d[i, 0]])
        off = (mid - mid[i]) @ nrm
        ta, tb = (lines.p0 - mid[i]) @ d[i], (lines.p1 - mid[i]) @ d[i]
        lo, hi = np.minimum(ta, tb), np.maximum(ta, tb)
        overlap = np.minimum(hi, hi[i]) - np.maximum(lo, lo[i])
        ok = (
            (np.abs(d @ d[i]) >= cos_tol)
            & (np.abs(off) > 0.05)
            & (overlap >= cfg.min_overlap_frac * np.minimum(ln, ln[i]))
        )
        short, long_ = np.minimum(ln, ln[i]), np.maximum(ln, ln[i])
        similar = short >= cfg.min_neighbour_ratio * long_
        # or a separator beside one that runs on through a back-to-back row (two stall depths long, the
        # shared back line crossing its middle): the short one a whole stall depth, lying along the long one
        half = (
            (short >= cfg.stall_depth[0])
            & (np.abs(long_ / np.maximum(short, 1e-9) - 2.0) <= 0.3)
            & (overlap >= 0.9 * short)
        )
        # or a parallel-stall tick beside a line that runs on through the same edge line (a square row's
        # outermost separator painted on as the next parallel row's end tick)
        tick = (
            (short >= cfg.parallel_depth[0])
            & (short <= cfg.parallel_depth[1] + cfg.cross_tol)
            & (long_ >= short + cfg.parallel_depth[0])
            & (overlap >= 0.9 * short)
            & (np.abs(off) >= cfg.parallel_length[0])
            & (np.abs(off) <= cfg.parallel_length[1])
        )
        for j in np.nonzero(ok & ~(similar | half) & tick)[0]:
            tick[j] = _runs_on_past_tick(lines, i, int(j), cfg)
        ok &= similar | half | tick
        for side, m in ((1, ok & (off > 0)), (-1, ok & (off < 0))):
            idx = np.nonzero(m)[0]
            if len(idx):
                idx = idx[np.argsort(np.abs(off[idx]), kind="stable")][:k]
                out[(i, side)] = [(float(abs(off[j])), int(j)) for j in idx]
    return out


def _runs_on_past_tick(lines: _Lines, a: int, b: int, cfg: SpotConfig) -> bool:
    """Of lines ``a`` and ``b``, the shorter (a parallel tick) ends at a line that crosses it and the
    longer one, and the longer one runs on through that crossing (it is crossed inside, a tick's depth or
    more from its ends)."""
    s_, l_ = (a, b) if lines.length[a] <= lines.length[b] else (b, a)
    ts, _, oks = _line_hits(lines, s_, lines.p0[s_], lines.d[s_], cfg.cross_tol)
    tl, _, okl = _line_hits(lines, l_, lines.p0[l_], lines.d[l_], cfg.cross_tol)
    at_end = np.minimum(np.abs(ts), np.abs(ts - lines.length[s_])) <= cfg.end_snap
    inside = (tl >= cfg.parallel_depth[0] - cfg.cross_tol) & (
        tl <= lines.length[l_] - cfg.parallel_depth[0] + cfg.cross_tol
    )
    cross = oks & okl & at_end & inside
    cross[[a, b]] = False
    return bool(cross.any())


def _pairs(neigh: dict[tuple[int, int], list[tuple[float, int]]]) -> list[tuple[int, int, float]]:
    """(i, j, spacing [m]): every line with its nearest neighbour on each side, each pair once."""
    found: dict[tuple[int, int], float] = {}
    for (i, _), cands in sorted(neigh.items()):
        dist, j = cands[0]
        found.setdefault((min(i, j), max(i, j)), dist)
    return [(i, j, s) for (i, j), s in sorted(found.items())]


def _line_hits(lines: _Lines, k: int, o: np.ndarray, d: np.ndarray, tol: float):
    """Where every other line crosses line k: (t along d from o [m], point (2,), u along the crossing
    line [m], mask of lines whose extent (± tol) contains the crossing and which cross at > 20°)."""
    e = lines.d
    pk, dk = lines.p0[k], lines.d[k]
    den = _cross(np.broadcast_to(dk, e.shape), e)
    ok = np.abs(den) > np.sin(np.radians(20.0))
    den = np.where(ok, den, 1.0)
    w = lines.p0 - pk
    s = _cross(w, e) / den  # along line k from its p0
    u = _cross(w, np.broadcast_to(dk, e.shape)) / den  # along crossing line from its p0
    ok &= (u >= -tol) & (u <= lines.length + tol)
    pts = pk + s[:, None] * dk
    t = (pts - o) @ d
    return t, pts, ok


def _sections(lines: _Lines, i: int, j: int, cfg: SpotConfig) -> list[dict]:
    """Cut the pair (i, j) by crossing lines into sections: dicts with corner points and closure."""
    d = lines.d[i]
    dj = lines.d[j] if lines.d[j] @ d >= 0 else -lines.d[j]
    d = (d + dj) / np.linalg.norm(d + dj)
    o = lines.mid[i]
    a0, a1 = _interval(lines, i, o, d)
    b0, b1 = _interval(lines, j, o, d)
    tol, reach = cfg.cross_tol, max(cfg.cross_tol, cfg.end_reach)
    ta, pa, oka = _line_hits(lines, i, o, d, tol)
    tb, pb, okb = _line_hits(lines, j, o, d, tol)
    ok = oka & okb & (ta >= a0 - reach) & (ta <= a1 + reach) & (tb >= b0 - reach) & (tb <= b1 + reach)
    ok[[i, j]] = False

    pi0 = lines.p0[i] + ((o + a0 * d - lines.p0[i]) @ lines.d[i]) * lines.d[i]
    pi1 = lines.p0[i] + ((o + a1 * d - lines.p0[i]) @ lines.d[i]) * lines.d[i]
    pj0 = lines.p0[j] + ((o + b0 * d - lines.p0[j]) @ lines.d[j]) * lines.d[j]
    pj1 = lines.p0[j] + ((o + b1 * d - lines.p0[j]) @ lines.d[j]) * lines.d[j]
    bounds = [
        dict(ta=a0, tb=b0, pa=pi0, pb=pj0, closed=False, line=-1),
        dict(ta=a1, tb=b1, pa=pi1, pb=pj1, closed=False, line=-1),
    ]
    cuts = [
        dict(ta=float(ta[k]), tb=float(tb[k]), pa=pa[k], pb=pb[k], closed=True, line=int(k))
        for k in np.nonzero(ok)[0]
    ]
    cuts += _split_cuts(
        lines,
        oka & (ta >= a0 - reach) & (ta <= a1 + reach) & ~ok,
        ta,
        pa,
        okb & (tb >= b0 - reach) & (tb <= b1 + reach) & ~ok,
        tb,
        pb,
        (i, j),
        cfg,
    )
    cuts.sort(key=lambda c: c["ta"] + c["tb"])
    inner = []
    for c in cuts:
        if abs(c["ta"] - a0) <= cfg.end_snap and abs(c["tb"] - b0) <= cfg.end_snap:
            bounds[0] = c
        elif abs(c["ta"] - a1) <= cfg.end_snap and abs(c["tb"] - b1) <= cfg.end_snap:
            bounds[1] = c
        else:
            inner.append(c)
    seq = [bounds[0]] + [c for c in inner if bounds[0]["ta"] < c["ta"] < bounds[1]["ta"]] + [bounds[1]]
    return seq


def _split_cuts(
    lines: _Lines, hit_a, ta, pa, hit_b, tb, pb, pair: tuple[int, int], cfg: SpotConfig
) -> list[dict]:
    """Crossings by one line seen in two collinear pieces, one piece on each line of the pair: the edge
    line behind a row of parked cars is mapped only where it shows between them (around the ticks or
    separators), so no single piece reaches both lines of a pair."""
    ka = [k for k in np.nonzero(hit_a)[0] if k not in pair]
    kb = [k for k in np.nonzero(hit_b)[0] if k not in pair]
    if not ka or not kb:
        return []
    cos_tol = np.cos(np.radians(cfg.collinear_angle_deg))
    out = []
    for a in ka:
        for b in kb:
            if a == b or abs(float(lines.d[b] @ lines.d[a])) < cos_tol:
                continue
            # the shorter piece's ends against the longer piece's line (a short piece's own direction
            # is the less certain one)
            ref, other = (a, b) if lines.length[a] >= lines.length[b] else (b, a)
            nrm = np.array([-lines.d[ref][1], lines.d[ref][0]])
            off = np.abs((np.array([lines.p0[other], lines.p1[other]]) - lines.p0[ref]) @ nrm)
            if off.max() <= cfg.collinear_offset:
                out.append(
                    dict(ta=float(ta[a]), tb=float(tb[b]), pa=pa[a], pb=pb[b], closed=True, line=int(a))
                )
    return out


def _lengthen_open_end(c0: dict, c1: dict, side: str, amount: float, end_is_c0: bool):
    """(c0, c1) with line ``side`` ("a"/"b")'s end at c0 (``end_is_c0``) or c1 moved ``amount`` [m] along
    the line, away from the other end (negative: towards it)."""
    end, other = (c0, c1) if end_is_c0 else (c1, c0)
    p_end, p_other = np.asarray(end[f"p{side}"], float), np.asarray(other[f"p{side}"], float)
    u = (p_end - p_other) / max(float(np.linalg.norm(p_end - p_other)), 1e-9)
    moved = dict(
        end,
        **{f"p{side}": p_end + amount * u, f"t{side}": end[f"t{side}"] + (-amount if end_is_c0 else amount)},
    )
    return (moved, c1) if end_is_c0 else (c0, moved)


def _clip_overlong(c0: dict, c1: dict, la: float, lb: float, dmin: float, dmax: float):
    """A section whose one line runs on past a plausible depth at an open end (a stray piece joined to
    a tick or separator) while the other is of plausible depth: the open end of the longer line is
    moved back to the shorter one's depth (the far end if both are open). Returns (c0, c1, clipped)."""
    short, long_ = min(la, lb), max(la, lb)
    if not (long_ > dmax and dmin <= short <= dmax) or (c0["closed"] and c1["closed"]):
        return c0, c1, False
    side = "a" if la > lb else "b"
    return (*_lengthen_open_end(c0, c1, side, short - long_, end_is_c0=c1["closed"]), True)


def _extend_short(c0: dict, c1: dict, la: float, lb: float, dmin: float, dmax: float, cfg: SpotConfig):
    """A section closed at one end whose one line stops short at the open end (worn paint, or a car
    hiding the last metres) while the other is of plausible depth: the short line's open end is moved
    out to the long one's depth, if it was seen over ``short_frac`` of it. Returns (c0, c1, extended)."""
    short, long_ = min(la, lb), max(la, lb)
    if c0["closed"] == c1["closed"] or not dmin <= long_ <= dmax or short < cfg.short_frac * long_:
        return c0, c1, False
    if long_ - short <= cfg.depth_mismatch and short >= dmin:
        return c0, c1, False
    side = "a" if la < lb else "b"
    return (*_lengthen_open_end(c0, c1, side, long_ - short, end_is_c0=c1["closed"]), True)


def _pair_angle(lines: _Lines, i: int, j: int, seq: list[dict]) -> float:
    """[deg] between the lines of pair (i, j) and its crossing lines (their mean), or its lines' ends
    where nothing crosses them."""
    d = lines.d[i] if lines.d[j] @ lines.d[i] >= 0 else -lines.d[i]
    along = d + lines.d[j]
    cuts = [c for c in seq if c["closed"]] or [seq[0], seq[-1]]
    across = np.mean([c["pb"] - c["pa"] for c in cuts], axis=0)
    cos = abs(float(along @ across)) / max(float(np.linalg.norm(along) * np.linalg.norm(across)), 1e-12)
    return float(np.degrees(np.arccos(min(1.0, cos))))


def _angle(c0: dict, c1: dict) -> float:
    """[deg] between the lines of a section (c0 → c1) and its ends: at a closed end the crossing line
    gives it; an open end's corners are the lines' own ends (good to a few centimetres only), averaged
    when both ends are open (or closed)."""
    along = 0.5 * ((c1["pa"] - c0["pa"]) + (c1["pb"] - c0["pb"]))
    ends = [c for c in (c0, c1) if c["closed"]] if c0["closed"] != c1["closed"] else [c0, c1]
    across = np.mean([c["pb"] - c["pa"] for c in ends], axis=0)
    cos = abs(float(along @ across)) / max(float(np.linalg.norm(along) * np.linalg.norm(across)), 1e-12)
    return float(np.degrees(np.arccos(min(1.0, cos))))


def _quad(c0: dict, c1: dict) -> np.ndarray:
    return np.array([c0["pa"], c1["pa"], c1["pb"], c0["pb"]])


def _outside_markings(lines: _Lines, edge: np.ndarray, inward: np.ndarray) -> int:
    """Line endpoints within 1.5 m of a point 1 m beyond ``edge`` (away from ``inward``)."""
    c = edge.mean(axis=0) - 1.0 * inward / max(np.linalg.norm(inward), 1e-9)
    ends = np.vstack((lines.p0, lines.p1))
    return int(np.sum(np.linalg.norm(ends - c, axis=1) < 1.5))


def _spots_from_pair(
    lines: _Lines, i: int, j: int, spacing: float, cfg: SpotConfig, pitch: float | None = None
) -> list[Spot]:
    wide = cfg.stall_width[0] <= spacing <= cfg.stall_width[1]
    # ticks of parallel stalls: a stall depth long, or two for two rows back to back, or a tick beside a
    # line that runs on through the edge line it ends at (a square row's separator painted on as a tick)
    short = max(lines.length[i], lines.length[j]) <= 2 * cfg.parallel_depth[1] + cfg.cross_tol
    tick = cfg.parallel_length[0] <= spacing <= cfg.parallel_length[1] and (
        short
        or (
            min(lines.length[i], lines.length[j]) <= cfg.parallel_depth[1] + cfg.cross_tol
            and _runs_on_past_tick(lines, i, j, cfg)
        )
    )
    # two stalls whose shared separator is hidden (a car parked over it, or in front of it from every
    # view the robot had): only in a row (``pitch``: the row's separator spacing, one of the lines has a
    # neighbour a stall width away) and where an end, middle or back line closes both lines, or, in a row
    # of bare separators, where the pair is two of the row's pitches wide and its ends line up
    double = (
        pitch is not None
        and not (wide or tick)
        and 2 * cfg.stall_width[0] <= spacing <= 2 * cfg.stall_width[1]
    )
    two_pitches = double and abs(spacing - 2.0 * pitch) <= cfg.row_extension_tol
    if not (wide or tick or double):
        return []
    wide = wide or double
    dmin, dmax = cfg.stall_depth if wide else cfg.parallel_depth
    seq = _sections(lines, i, j, cfg)
    if wide:  # an angled stall is deeper along its lines: a car's width reaches into the lean
        phi = _pair_angle(lines, i, j, seq)
        lean = cfg.lean_width / np.tan(np.radians(max(phi, cfg.angled_range_deg[0])))
        dmin, dmax = dmin + lean, dmax + lean
    # split over-long sections without a middle line in half (back-to-back rows, middle line missing)
    full = []
    for c0, c1 in itertools.pairwise(seq):
        la, lb = c1["ta"] - c0["ta"], c1["tb"] - c0["tb"]
        if (
            2 * dmin <= min(la, lb)
            and max(la, lb) <= 2 * dmax
            and not (c0["closed"] and c1["closed"])
            and (wide or not (c0["closed"] or c1["closed"]))  # bare ticks of two rows
        ):
            m = dict(
                ta=0.5 * (c0["ta"] + c1["ta"]),
                tb=0.5 * (c0["tb"] + c1["tb"]),
                pa=0.5 * (c0["pa"] + c1["pa"]),
                pb=0.5 * (c0["pb"] + c1["pb"]),
                closed=False,
                line=-2,
            )
            full += [(c0, m), (m, c1)]
        else:
            full.append((c0, c1))
    out = []
    for c0, c1 in full:
        la, lb = c1["ta"] - c0["ta"], c1["tb"] - c0["tb"]
        c0, c1, clipped = _clip_overlong(c0, c1, la, lb, dmin, dmax)
        if clipped:
            la = lb = min(la, lb)
        else:
            c0, c1, clipped = _extend_short(c0, c1, la, lb, dmin, dmax, cfg)
            if clipped:
                la = lb = max(la, lb)
        if not (dmin <= la <= dmax and dmin <= lb <= dmax) or abs(la - lb) > cfg.depth_mismatch:
            continue
        poly = _quad(c0, c1)
        along = 0.5 * ((c1["pa"] - c0["pa"]) + (c1["pb"] - c0["pb"]))
        phi = _angle(c0, c1)
        if not wide and abs(phi - 90.0) <= cfg.perpendicular_tol_deg:
            kind = "parallel"
        elif wide and cfg.angled_range_deg[0] <= phi:
            kind = "perpendicular" if abs(phi - 90.0) <= cfg.row_square_tol_deg else "angled"  # per row later
        else:
            continue
        bare = 1.0
        if kind == "parallel" and not (c0["closed"] or c1["closed"]):
            # parallel stalls are bounded by ticks on an edge line; without one, by a row of ticks: two
            # rows back to back (the half of a split pair), or two ticks whose ends line up
            half = c0.get("line") == -2 or c1.get("line") == -2
            aligned = max(abs(c0["ta"] - c0["tb"]), abs(c1["ta"] - c1["tb"])) <= cfg.tick_align
            if not (half or aligned):
                continue
            bare = 0.75
        # entrance: the open end; if both (or neither) are open, the end with no markings beyond it
        e0, e1 = np.array([c0["pa"], c0["pb"]]), np.array([c1["pa"], c1["pb"]])
        if c0["closed"] != c1["closed"]:
            ent = e1 if c0["closed"] else e0
        elif (c0.get("line") == -2) != (c1.get("line") == -2):  # half of a back-to-back pair: the outer end
            ent = e1 if c0.get("line") == -2 else e0
        else:
            ent = e1 if _outside_markings(lines, e1, -along) < _outside_markings(lines, e0, along) else e0
        conf = 0.95 if (c0["closed"] or c1["closed"]) else 0.8
        if c0.get("line") == -2 or c1.get("line") == -2:
            conf *= 0.8
        conf *= float(np.exp(-(((la - lb) / 0.8) ** 2))) * (0.9 if clipped else 1.0) * bare
        if kind == "parallel":
            conf *= float(np.exp(-(((phi - 90.0) / 20.0) ** 2)))
        bounding = tuple(k for k in (i, j, c0.get("line", -1), c1.get("line", -1)) if k >= 0)
        if not double:
            out.append(Spot(ccw(poly), kind, ent, round(conf, 4), bounding, float(phi)))
        elif (c0["closed"] or c1["closed"]) or (
            two_pitches and max(abs(c0["ta"] - c0["tb"]), abs(c1["ta"] - c1["tb"])) <= cfg.tick_align
        ):  # split across, halfway between the two lines
            m0, m1 = 0.5 * (c0["pa"] + c0["pb"]), 0.5 * (c1["pa"] + c1["pb"])
            em = 0.5 * (ent[0] + ent[1])
            for half, e in (
                (np.array([c0["pa"], c1["pa"], m1, m0]), np.array([ent[0], em])),
                (np.array([m0, m1, c1["pb"], c0["pb"]]), np.array([em, ent[1]])),
            ):
                out.append(Spot(ccw(half), kind, e, round(0.7 * conf, 4), bounding, float(phi)))
    return out


def _arms(arms: tuple[float, float], lo: float, hi: float, tee: bool) -> list[tuple[float, float]] | None:
    """The usable arms (sign, length) of a line on either side of a crossing: each in [lo, hi], or one
    shorter (a car hid its end) taken as long as the other (its length × 0.8 as a confidence); with
    ``tee`` an arm of less than 0.3 m has no stalls (a T: one row). None when nothing fits."""
    ok = [lo <= a <= hi for a in arms]
    if all(ok):
        return [(-1.0, arms[0]), (1.0, arms[1])]
    if tee and any(ok) and min(arms) < 0.3:
        k = int(np.argmax(ok))
        return [((-1.0, 1.0)[k], arms[k])]
    if any(ok) and min(arms) >= 0.3:
        long_ = arms[int(np.argmax(ok))]
        return [(-1.0, long_), (1.0, long_)]
    return None


def _clusters(lines: _Lines, separators: set[int], cfg: SpotConfig) -> list[Spot]:
    """Spots around a cross of two lines that bound no pair: four 2×2-cluster stalls where a long line
    (two stall depths: the separators of an unoutlined cluster) crosses a short one (two stall widths)
    at its middle; and parallel stalls where a tick (one stall depth, or two for rows back to back)
    crosses or meets an edge line that runs on one stall length each way (parallel rows whose end ticks
    are not painted). An arm a car hid is taken as long as the other (confidence × 0.8)."""
    out = []
    n = len(lines)
    d, ln = lines.d, lines.length
    kinds = (
        ("cluster2x2", cfg.cluster_depth_arm, cfg.cluster_width_arm, False),
        ("parallel", cfg.parallel_length, cfg.parallel_depth, True),
    )
    for p in range(n):
        if p in separators:
            continue
        for q in range(n):
            if q == p or q in separators or abs(d[p] @ d[q]) > np.cos(np.radians(70.0)):
                continue
            den = float(_cross(d[p], d[q]))
            w = lines.p0[q] - lines.p0[p]
            s = float(_cross(w, d[q])) / den
            u = float(_cross(w, d[p])) / den
            arms_p, arms_q = (s, ln[p] - s), (u, ln[q] - u)
            if min(arms_p) < -cfg.cross_tol or min(arms_q) < -cfg.cross_tol:
                continue  # they do not cross
            x = lines.p0[p] + s * d[p]
            fits = []
            for kind, (plo, phi), (qlo, qhi), tee in kinds:
                ap = _arms(arms_p, plo, phi, False)
                aq = _arms(arms_q, qlo, qhi, tee)
                if ap is not None and aq is not None:
                    typ = cfg.typical_cluster if kind == "cluster2x2" else cfg.typical_parallel
                    dev = abs(ap[-1][1] / typ[0] - 1.0) + abs(aq[-1][1] / typ[1] - 1.0)
                    fits.append((dev, kind, ap, aq, (plo, qlo)))
            # a cross that fits both kinds (stalls of 6–7 m by 2.5 m) is the kind it is more typical of
            for _, kind, ap, aq, (plo, qlo) in sorted(fits, key=lambda f: f[0])[:1]:
                completed = min(arms_p) < plo or (len(aq) == 2 and min(arms_q) < qlo)
                sym = abs(arms_p[0] - arms_p[1]) if not completed else 0.0
                sym += abs(arms_q[0] - arms_q[1]) if len(aq) == 2 and not completed else 0.0
                conf = 0.9 * float(np.exp(-((sym / 1.5) ** 2))) * (0.8 if completed else 1.0)
                for sp, lp in ap:
                    for sq, lq in aq:
                        vp, vq = sp * lp * d[p], sq * lq * d[q]
                        poly = np.array([x, x + vp, x + vp + vq, x + vq])
                        # the open side: a cluster's at its separators' outer ends, a parallel stall's
                        # across its tick from the edge line
                        ent = (
                            np.array([x + vp, x + vp + vq])
                            if kind == "cluster2x2"
                            else np.array([x + vq, x + vp + vq])
                        )
                        out.append(Spot(ccw(poly), kind, ent, round(conf, 4), (p, q)))
    return out


def _suppress(spots: list[Spot], iou_max: float) -> list[Spot]:
    """Keep spots in decreasing confidence unless they overlap a kept one by IoU > ``iou_max``."""
    spots = [
        s for s in sorted(spots, key=lambda s: -s.confidence) if s.shape().is_valid and s.shape().area > 0
    ]
    shapes = [s.shape() for s in spots]
    tree = STRtree(shapes)
    kept_flag = np.zeros(len(spots), dtype=bool)
    for k, g in enumerate(shapes):
        near = [int(m) for m in tree.query(g) if kept_flag[int(m)]]
        if any(g.intersection(shapes[m]).area / max(g.union(shapes[m]).area, 1e-12) > iou_max for m in near):
            continue
        kept_flag[k] = True
    return [s for s, f in zip(spots, kept_flag) if f]


def _pair_spots(lines: _Lines, neigh, cfg: SpotConfig) -> list[tuple[int, int, float, list[Spot]]]:
    """Spots between each line and, per side, the nearest neighbour that bounds any (a shorter stray
    line in between that bounds none is passed over)."""
    tried: dict[tuple[int, int], list[Spot]] = {}
    spacing: dict[tuple[int, int], float] = {}

    def row_pitch(k: int, spacing: float) -> float | None:
        """The spacing of line k's neighbours at a stall width (it separates stalls of a row), the one
        nearest half of ``spacing``; None: no such neighbour."""
        near = [
            d
            for side in (1, -1)
            for d, _ in neigh.get((k, side), ())
            if cfg.stall_width[0] <= d <= cfg.stall_width[1]
        ]
        return min(near, key=lambda d: abs(2.0 * d - spacing)) if near else None

    def stall_line(k: int) -> bool:
        return any(
            cfg.stall_width[0] <= d <= cfg.stall_width[1]
            for side in (1, -1)
            for d, _ in neigh.get((k, side), ())
        )

    ln = lines.length
    for (i, _), cands in sorted(neigh.items()):
        for dist, j in cands:
            key = (min(i, j), max(i, j))
            if key not in tried:
                pitches = [q for q in (row_pitch(key[0], dist), row_pitch(key[1], dist)) if q is not None]
                pitch = min(pitches, key=lambda q: abs(2.0 * q - dist)) if pitches else None
                tried[key] = _spots_from_pair(lines, key[0], key[1], dist, cfg, pitch=pitch)
                spacing[key] = dist
            # a line as long as this one bounds what lies between them even where that is no stall (the
            # gap between two 2×2 clusters), if it is a stall line itself, a stall width from another
            # line: shorter stray lines, and lines with no such neighbour (paint seen on a car inside a
            # stall), are passed over
            if tried[key] or (ln[j] >= 0.8 * ln[i] and dist > cfg.double_line_gap[1] and stall_line(j)):
                break
    return [(i, j, spacing[(i, j)], spots) for (i, j), spots in sorted(tried.items()) if spots]


def _extend_rows(lines: _Lines, found, cfg: SpotConfig) -> _Lines:
    """Add a virtual outermost separator where a row's last line has stalls on one side only and a
    line crossing it (the end/back line) runs on by one stall pitch on the other (rows whose outermost
    separator is not painted).

    An angled row's back line spans the row's whole extent, so it also overhangs the separators by their
    lean along it (``La cos θ``) at the end they lean away from, painted or not: there the overhang of a
    missing separator is a pitch *plus* the lean, and a lean alone (about a pitch at 60°) is not one.
    Not for a square row where the overhang bounds an angled stall across the line: an angled row's back
    line, shared with a square row, overhangs that row by its lean.

    A separator of stall depth that bounds no stall at all is a row of two whose end separators are not
    painted (half of a two-by-two block, or a short row between islands) when the crossing line runs on
    past it on *both* sides by one and the same pitch (the side the separator leans away from: by that
    pitch plus the lean), a stall width across, and no line crosses its entrance end (it is open): the
    pitch is measured twice, so a stray line that happens to cross another one is not taken for a row,
    nor is a line that spans the gap between two others. It gets a virtual separator on each side."""
    d, mid, ln = lines.d, lines.mid, lines.length
    sides: dict[int, list[tuple[int, float]]] = {}
    for i, j, spacing, _ in found:
        for a, b in ((i, j), (j, i)):
            nrm = np.array([-d[a, 1], d[a, 0]])
            sides.setdefault(a, []).append((1 if (mid[b] - mid[a]) @ nrm > 0 else -1, spacing))
    cos_tol = np.cos(np.radians(cfg.parallel_tol_deg))
    angled = [s.shape().boundary for *_, spots in found for s in spots if s.type == "angled"]
    lo, hi = np.cos(np.radians(cfg.angled_range_deg[1])), np.cos(np.radians(cfg.angled_range_deg[0]))
    new0: list[np.ndarray] = []
    new1: list[np.ndarray] = []

    def crossings(a: int):
        """Per line crossing line ``a`` within its extent, square or at an angled stall's angle: its index,
        the crossing point, whether it is square, sin of the crossing angle and the lean of ``a`` along it."""
        t, pts, ok = _line_hits(lines, a, lines.p0[a], d[a], cfg.cross_tol)
        ok &= (t >= -cfg.cross_tol) & (t <= ln[a] + cfg.cross_tol)
        ok[a] = False
        cosang = np.abs(d @ d[a])
        square = cosang <= np.sin(np.radians(cfg.row_square_tol_deg))
        ok &= square | ((cosang >= lo) & (cosang <= hi))
        for c in np.nonzero(ok)[0]:
            sin_th = float(np.sqrt(max(1.0 - cosang[c] ** 2, 1e-12)))
            far = max((lines.p0[a], lines.p1[a]), key=lambda q: float(np.linalg.norm(q - pts[c])))
            lean = float((pts[c] - far) @ d[c])  # the separator's lean along the crossing line, signed
            yield c, pts[c], bool(square[c]), sin_th, lean, float(t[c])

    def add(a: int, c: int, at: np.ndarray, v: np.ndarray, shift: np.ndarray, square: bool) -> None:
        """A virtual copy of separator ``a`` moved by ``shift``, for the overhang ``v`` of line ``c`` from
        ``at``, unless a line is there already or, for a square row, that overhang bounds an angled stall
        (an angled row's lean; an angled row's own expected overhang has the lean in it already)."""
        over = Point(*(at + 0.5 * v))  # the middle of the overhang: bounds an angled stall?
        if square and any(b.distance(over) < 0.3 for b in angled):
            return
        q0, q1 = lines.p0[a] + shift, lines.p1[a] + shift
        qm = 0.5 * (q0 + q1)
        nrm = np.array([-d[a, 1], d[a, 0]])
        off = np.abs((mid - qm) @ nrm)
        # a line is already there when a parallel one covers half the virtual separator: a stub
        # that only touches its end (a kerb corner, a car's edge) does not count
        s0, s1 = (lines.p0 - q0) @ d[a], (lines.p1 - q0) @ d[a]
        cover = np.clip(np.maximum(s0, s1), 0.0, ln[a]) - np.clip(np.minimum(s0, s1), 0.0, ln[a])
        if np.any((np.abs(d @ d[a]) >= cos_tol) & (off < 0.3) & (cover >= 0.5 * ln[a])):
            return
        if any(np.linalg.norm(0.5 * (b0 + b1) - qm) < 0.3 for b0, b1 in zip(new0, new1)):
            return
        new0.append(q0)
        new1.append(q1)

    for a, lst in sorted(sides.items()):
        if len({sd for sd, _ in lst}) != 1:
            continue
        side, spacing = lst[0][0], float(np.mean([sp for _, sp in lst]))
        nrm = np.array([-d[a, 1], d[a, 0]])
        for c, at, square, sin_th, lean, _ in crossings(a):
            dc = d[c]
            for e in (lines.p0[c], lines.p1[c]):
                v = e - at
                h, along = float(v @ nrm), float(v @ dc)
                expect = spacing
                if not square and along * lean < 0:  # against the lean: the line overhangs by it too
                    expect += abs(lean) * sin_th
                if -side * h <= 0 or abs(abs(h) - expect) > cfg.row_extension_tol:
                    continue
                add(a, c, at, v, v if square else dc * np.sign(along) * spacing / sin_th, square)
    lone = [
        a
        for a in range(len(lines))
        if a not in sides and not lines.virtual[a] and cfg.stall_depth[0] <= ln[a] <= cfg.stall_depth[1]
    ]
    for a in lone:
        nrm = np.array([-d[a, 1], d[a, 0]])
        cross = list(crossings(a))
        at_t = [x[-1] for x in cross]  # where along ``a`` each crossing line crosses it
        for c, at, square, sin_th, lean, tc in cross:
            # the entrance end (both ends, for a separator through a back line) is open: a line that spans
            # the gap between two others is no separator
            ends = [e for e in (0.0, float(ln[a])) if abs(e - tc) > cfg.end_snap]
            if any(abs(e - t) <= cfg.end_snap for e in ends for t in at_t):
                continue
            dc = d[c]
            runs = []  # per end of the crossing line: (its overhang less the lean, across a), along it
            for e in (lines.p0[c], lines.p1[c]):
                v = e - at
                h, along = abs(float(v @ nrm)), float(v @ dc)
                if not square and along * lean < 0:
                    h -= abs(lean) * sin_th
                runs.append((h, along, v))
            (h0, t0, _), (h1, t1, _) = runs
            pitch = 0.5 * (h0 + h1)
            if t0 * t1 >= 0 or abs(h0 - h1) > cfg.row_extension_tol:
                continue
            if not cfg.stall_width[0] <= pitch <= cfg.stall_width[1]:
                continue
            for h, along, v in runs:
                add(a, c, at, v, dc * np.sign(along) * h / sin_th, square)
    if not new0:
        return lines
    return _Lines(
        np.vstack((lines.p0, new0)),
        np.vstack((lines.p1, new1)),
        np.concatenate((lines.virtual, np.ones(len(new0), dtype=bool))),
    )


def _row_edge_angle(lines: _Lines, members: Sequence[int], cfg: SpotConfig) -> float | None:
    """[deg] between a row's separators (``members``, three or more) and the straighter of its two edges:
    the line fitted (total least squares) through the separators' ends on each side, the side whose ends
    lie closer to their line (RMS at most ``cfg.row_edge_rms``). One end of a pair alone is good to a few
    centimetres, which is a few degrees across a stall; an edge through every end of the row is good to a
    fraction of that, and a separator that runs on past the row (into the next row, through a gap in
    its back line) leaves the other edge straight. None: fewer than three separators or no straight edge."""
    if len(members) < 3:
        return None
    d = lines.d[list(members)]
    d = d * np.where(d @ d[0] >= 0, 1.0, -1.0)[:, None]
    a = d.sum(axis=0) / np.linalg.norm(d.sum(axis=0))
    ends = np.stack([lines.p0[list(members)], lines.p1[list(members)]], axis=1)  # (m, 2, 2)
    t = ends @ a
    low = ends[np.arange(len(members)), np.argmin(t, axis=1)]
    high = ends[np.arange(len(members)), np.argmax(t, axis=1)]
    best = None
    for pts in (low, high):
        q = pts - pts.mean(axis=0)
        _, sv, vt = np.linalg.svd(q, full_matrices=False)
        rms = float(sv[1]) / np.sqrt(len(pts))
        if rms <= cfg.row_edge_rms and (best is None or rms < best[0]):
            best = (rms, vt[0])
    if best is None:
        return None
    return float(np.degrees(np.arccos(min(1.0, abs(float(a @ best[1]))))))


def _type_rows(lines: _Lines, found, cfg: SpotConfig):
    """Perpendicular or angled per row, not per stall: the stalls of pairs that share a separator form a
    row, and the row's angle decides for all of them, so an 80° row is angled and a square one with
    ragged line ends perpendicular. The row's angle is that of its straighter edge
    (:func:`_row_edge_angle`), else the median of its stalls' measured angles (each from one pair's
    ends, good to a few degrees where no crossing line closes it)."""
    wide = [(i, j) for i, j, _, spots in found if spots and spots[0].type in ("perpendicular", "angled")]
    label = components(1 + max((max(i, j) for i, j, _, _ in found), default=-1), wide)
    angles: dict[int, list[float]] = {}
    members: dict[int, set[int]] = {}
    for i, j, _, spots in found:
        if (i, j) in wide:
            angles.setdefault(int(label[i]), []).extend(s.angle for s in spots)
            members.setdefault(int(label[i]), set()).update((i, j))
    row_angle = {k: _row_edge_angle(lines, sorted(m), cfg) for k, m in members.items()}
    out = []
    for i, j, sp, spots in found:
        if (i, j) in wide:
            k = int(label[i])
            phi = row_angle[k] if row_angle[k] is not None else float(np.median(angles[k]))
            kind = "perpendicular" if abs(phi - 90.0) <= cfg.row_square_tol_deg else "angled"
            spots = [replace(s, type=kind) for s in spots]
        out.append((i, j, sp, spots))
    return out


def _retype_clusters(lines: _Lines, found, pairs: list[tuple[int, int, float]], cfg: SpotConfig):
    """Perpendicular stalls in runs of at most two whose outer line has a neighbour a cluster gap
    away are 2×2 clusters (clusters drawn with full outlines), and so is a block of four on its own:
    two stalls wide and two deep, their separators running through both (an isolated 2×2 cluster; two
    back-to-back rows of perpendicular stalls are longer)."""
    ln = lines.length
    gap_adjacent = {
        k
        for i, j, sp in pairs
        if cfg.cluster_gap[0] <= sp <= cfg.cluster_gap[1] and min(ln[i], ln[j]) >= 0.8 * max(ln[i], ln[j])
        for k in (i, j)
    }
    edges = [(i, j) for i, j, _, spots in found if all(s.type == "perpendicular" for s in spots)]
    label = components(len(ln), edges)
    comp_edges: dict[int, int] = {}
    comp_gap: dict[int, bool] = {}
    comp_spots: dict[int, int] = {}
    for i, j, _, spots in found:
        if (i, j) not in edges:
            continue
        r = int(label[i])
        comp_edges[r] = comp_edges.get(r, 0) + 1
        comp_gap[r] = comp_gap.get(r, False) or i in gap_adjacent or j in gap_adjacent
        comp_spots[r] = comp_spots.get(r, 0) + len(spots)
    block = {r for r, n in comp_edges.items() if n == 2 and comp_spots[r] == 4}
    out = []
    for i, j, sp, spots in found:
        r = int(label[i]) if (i, j) in set(edges) else None
        if r is not None and comp_edges[r] <= 2 and (comp_gap[r] or r in block):
            spots = [replace(s, type="cluster2x2") for s in spots]
        out.append((i, j, sp, spots))
    return out


def detect_spots(map_segments: Sequence[LineSegment], config: SpotConfig | None = None) -> list[Spot]:
    """Spots from the mapped line segments (frame ``map``) alone; recomputed from scratch each call."""
    cfg = config or SpotConfig()
    lines = _prepare(map_segments, cfg)  # drop fragments, fuse double lines
    lines = _fuse_doubles(_complete_rows(lines, cfg), cfg)  # separators seen in part, between two that agree
    neigh = _neighbours(lines, cfg)  # near-parallel neighbours on each side
    found = _pair_spots(lines, neigh, cfg)  # cut pairs into sections, type, entrance
    extended = _extend_rows(lines, found, cfg)  # unpainted outermost separators
    if len(extended) > len(lines):
        lines = extended
        neigh = _neighbours(lines, cfg)
        found = _pair_spots(lines, neigh, cfg)
    found = _type_rows(lines, found, cfg)  # perpendicular or angled, row by row
    found = _retype_clusters(lines, found, _pairs(neigh), cfg)  # outlined 2x2 clusters
    spots = [s for *_, ss in found for s in ss]
    separators = {k for i, j, *_ in found for k in (i, j)}
    spots += _clusters(lines, separators, cfg)  # 2x2 crosses
    spots = [
        replace(s, confidence=round(s.confidence * 0.85, 4)) if any(lines.virtual[k] for k in s.lines) else s
        for s in spots
    ]
    kept = _suppress(spots, cfg.nms_iou)
    return sorted(
        kept, key=lambda s: (round(float(s.polygon[:, 0].mean()), 3), round(float(s.polygon[:, 1].mean()), 3))
    )
