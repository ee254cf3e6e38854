"""Incremental line-marking map, after the SPR thesis (docs/architecture.md, Sources).

Each segment perception reports in ``base_link`` is moved into ``map`` with the robot pose. An R-tree
over the map segments' bounding boxes finds the few map segments near it; those that pass the angle,
perpendicular-offset and longitudinal overlap-or-gap gates are merged with it into one segment. The
merge is a support-weighted average kept as running sums (so the result does not depend on the order
in which observations arrive, up to the gates and, past ``SEEN_KEEP`` views that saw one end, to which of
those are kept):

- direction: the doubled-angle vector sum ``Σ w (cos 2θ, sin 2θ)`` (sign-free, so p0/p1 order is moot),
- position: the weighted centroid ``Σ w m / Σ w`` of the observations' midpoints (on the line),
- width: ``Σ w width / Σ w``; colour: the mean yellowness of the observations that measured one,
- extent: at each end, the median of the observed endpoints that lie within ``END_BAND`` of the
  outermost one (of the ``END_KEEP`` outermost kept), projected onto the merged line. The views that
  saw the end scatter about it, and their outermost one alone would overshoot it by twice their spread;
  views that cut the line short (the image's edge, a car in front) end well inside it and drop out.
  That median of the outermost views still lies outwards of the end by about their spread (2–3 cm).
  Where perception says which views saw the paint's end itself (``LineSegment.seen``: bare ground
  beyond it), the end is the median of those views' endpoints within ``SEEN_WINDOW`` of that first
  estimate, when there are at least ``SEEN_MIN`` of them: an estimate without the outward bias. It is
  the read-out only: the gates and the index below use the outermost views' extent, so which
  observations make one line does not depend on it.

A merged segment is re-indexed (delete + insert). Each update touches only the R-tree neighbourhood
of the new segment, so its cost does not grow with the map (``bench_line_map`` measures it).
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field, replace

import numpy as np
import shapely
from rtree import index

from mapping.graph import components
from perception.geometry import Pose2
from perception.types import LineSegment, segment_arrays


@dataclass(frozen=True)
class LineMapConfig:
    """Association gates of the line map.

    angle_gate_deg [deg]: largest direction difference of segments that merge.
    offset_gate [m]: largest perpendicular distance between the two lines where they meet.
    gap_gate [m]: largest longitudinal gap between collinear segments that merge (overlap is < 0).
    min_support: segments with less support are left out of ``segments()``.
    index_pad [m]: the R-tree holds each bounding box grown by this much, so a merge that grows a
    segment by less needs no re-indexing (R-tree deletes are the costly operation).
    """

    angle_gate_deg: float = 6.0
    offset_gate: float = 0.15
    gap_gate: float = 0.5
    min_support: int = 1
    index_pad: float = 0.25

    def __post_init__(self) -> None:
        if not (0.0 < self.angle_gate_deg < 45.0):
            raise ValueError(f"angle_gate_deg={self.angle_gate_deg} must be in (0, 45)")
        if self.offset_gate <= 0.0 or self.gap_gate < 0.0 or self.index_pad < 0.0:
            raise ValueError(
                f"offset_gate={self.offset_gate} must be > 0, gap_gate={self.gap_gate} and "
                f"index_pad={self.index_pad} >= 0"
            )


END_KEEP = 12
"""observed endpoints kept at each end of a map segment (the outermost ones)"""

END_BAND = 0.12
"""[m] the observed endpoints this close to the outermost one make a segment's end (their median)"""

SEEN_KEEP = 96
"""observed endpoints kept at each end of a map segment among those whose view saw the paint end there
(spread evenly over them when there are more)"""

SEEN_WINDOW = 0.25
"""[m] the seen endpoints this close to an end's outermost-views estimate make the end (their median): the
paint's end seen from every side, not the end of a worn piece short of it"""

SEEN_MIN = 3
"""seen endpoints an end needs before their median replaces the outermost-views estimate"""


@dataclass
class _Track:
    """Sufficient statistics of one map segment (support-weighted sums), its outermost observed
    endpoints at each end (raw points, not projected; at most ``END_KEEP`` each) and the observed
    endpoints whose view saw the paint end there (at most ``SEEN_KEEP`` each)."""

    w: float  # Σ support
    sm: np.ndarray  # Σ w * midpoint (2,)
    s2: np.ndarray  # Σ w * (cos 2θ, sin 2θ) (2,)
    sw: float  # Σ w * width
    lo: np.ndarray  # (k,2) observed endpoints at the low end of the line's direction
    hi: np.ndarray  # (k,2) at the high end
    sy: float = 0.0  # Σ w * yellow over the observations that measured a colour
    wy: float = 0.0  # Σ w over them
    lo_seen: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (k,2) seen endpoints, low end
    hi_seen: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # at the high end

    @staticmethod
    def from_points(
        p0: np.ndarray,
        p1: np.ndarray,
        width: float,
        support: float,
        yellow: float = -1.0,
        seen: tuple[bool, bool] = (False, False),
    ) -> _Track:
        d = p1 - p0
        th = np.arctan2(d[1], d[0])
        w = float(max(support, 1))
        coloured = yellow >= 0.0
        t = _Track(
            w,
            w * 0.5 * (p0 + p1),
            w * np.array([np.cos(2 * th), np.sin(2 * th)]),
            w * width,
            np.array([p0], dtype=float),
            np.array([p1], dtype=float),
            w * float(yellow) if coloured else 0.0,
            w if coloured else 0.0,
            np.array([p0], dtype=float) if seen[0] else np.zeros((0, 2)),
            np.array([p1], dtype=float) if seen[1] else np.zeros((0, 2)),
        )
        if (p1 - p0) @ t.direction() < 0:  # lo is the low end along the direction
            t.lo, t.hi = t.hi, t.lo
            t.lo_seen, t.hi_seen = t.hi_seen, t.lo_seen
        return t

    @property
    def ends(self) -> np.ndarray:
        """(2,2) the outermost observed endpoints (raw points)."""
        return np.array([self.lo[0], self.hi[0]])

    # geometry derived from the sums ------------------------------------------------------------
    def centre(self) -> np.ndarray:
        return self.sm / self.w

    def direction(self) -> np.ndarray:
        th = 0.5 * np.arctan2(self.s2[1], self.s2[0])
        return np.array([np.cos(th), np.sin(th)])

    def endpoints(self, seen: bool = True) -> np.ndarray:
        """(2,2) endpoints on the merged line: at each end the median of the observed endpoints near the
        outermost one or, where enough views saw the paint end (and ``seen``), of theirs near it;
        projected (see the module doc). The association gates and the index use ``seen=False``: which
        observations belong to one line is decided on the extent the views covered."""
        c, d = self.centre(), self.direction()
        lo = _end_cluster(-((self.lo - c) @ d))
        hi = _end_cluster((self.hi - c) @ d)
        if seen:
            lo, hi = _seen_end(-((self.lo_seen - c) @ d), lo), _seen_end((self.hi_seen - c) @ d, hi)
        return np.array([c - lo * d, c + hi * d])

    def bbox(self) -> tuple[float, float, float, float]:
        e = self.endpoints(seen=False)
        lo, hi = e.min(axis=0), e.max(axis=0)
        return (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))

    def merged(self, other: _Track) -> _Track:
        t = _Track(
            self.w + other.w,
            self.sm + other.sm,
            self.s2 + other.s2,
            self.sw + other.sw,
            self.lo,
            self.hi,
            self.sy + other.sy,
            self.wy + other.wy,
        )
        c, d = t.centre(), t.direction()
        lo, hi, lo_seen, hi_seen = [], [], [], []
        for tr in (self, other):  # each track's ends, by the merged direction (a reversed one swaps)
            same = ((tr.lo - c) @ d).min() <= ((tr.hi - c) @ d).min()
            lo.append(tr.lo if same else tr.hi)
            hi.append(tr.hi if same else tr.lo)
            lo_seen.append(tr.lo_seen if same else tr.hi_seen)
            hi_seen.append(tr.hi_seen if same else tr.lo_seen)
        lo_pts, hi_pts = np.vstack(lo), np.vstack(hi)
        t.lo = lo_pts[np.argsort((lo_pts - c) @ d, kind="stable")][:END_KEEP]
        t.hi = hi_pts[np.argsort(-((hi_pts - c) @ d), kind="stable")][:END_KEEP]
        t.lo_seen, t.hi_seen = _thinned(np.vstack(lo_seen)), _thinned(np.vstack(hi_seen))
        return t

    def segment(self) -> LineSegment:
        e = self.endpoints()
        return LineSegment(
            (float(e[0, 0]), float(e[0, 1])),
            (float(e[1, 0]), float(e[1, 1])),
            width=float(self.sw / self.w),
            support=int(round(self.w)),
            frame="map",
            yellow=float(self.sy / self.wy) if self.wy > 0 else -1.0,
        )


def _end_cluster(t: np.ndarray) -> float:
    """The end [m] along a line from endpoint positions ``t`` at its high end: the median of those
    within ``END_BAND`` of the outermost."""
    return float(np.median(t[t >= t.max() - END_BAND]))


def _seen_end(t: np.ndarray, first: float) -> float:
    """The end [m] along a line at its high end from the positions ``t`` of the endpoints whose views saw
    the paint end: their median within ``SEEN_WINDOW`` of the outermost views' estimate ``first``, or
    ``first`` when fewer than ``SEEN_MIN`` lie there."""
    near = t[np.abs(t - first) <= SEEN_WINDOW]
    return float(np.median(near)) if len(near) >= SEEN_MIN else first


def _thinned(pts: np.ndarray) -> np.ndarray:
    """At most ``SEEN_KEEP`` of the (k,2) points, spread evenly over them (in their order)."""
    if len(pts) <= SEEN_KEEP:
        return pts
    return pts[np.linspace(0, len(pts) - 1, SEEN_KEEP).round().astype(int)]


def _gates_pass(a: _Track, b: _Track, cos_gate: float, offset_gate: float, gap_gate: float) -> bool:
    """Angle, perpendicular-offset and longitudinal overlap-or-gap gates between two segments (a piece
    overlapping the other by less than half its length: both its ends within the offset gate)."""
    da, db = a.direction(), b.direction()
    if abs(float(da @ db)) < cos_gate:
        return False
    ref, oth = (a, b) if a.w >= b.w else (b, a)
    c, d = ref.centre(), ref.direction()
    n = np.array([-d[1], d[0]])
    er, eo = ref.endpoints(seen=False), oth.endpoints(seen=False)
    tr, to = (er - c) @ d, (eo - c) @ d
    r0, r1 = tr.min(), tr.max()
    o0, o1 = to.min(), to.max()
    gap = max(r0, o0) - min(r1, o1)
    if gap > gap_gate:
        return False
    # offset of the other line from the reference where the two meet (centre of overlap or of gap)
    tm = 0.5 * (max(r0, o0) + min(r1, o1))
    do = oth.direction()
    if abs(float(do @ d)) < 1e-9:
        return False
    oc = oth.centre()
    s = (tm - float((oc - c) @ d)) / float(do @ d)
    q = oc + s * do
    if abs(float((q - c) @ n)) > offset_gate:
        return False
    # a piece that continues the line rather than overlapping it must lie along it end to end: two
    # lines meeting at a small angle (a separator and the tick beyond the back line) are a junction
    if -gap < 0.5 * (o1 - o0):
        return bool(np.abs((eo - c) @ n).max() <= offset_gate)
    return True


class LineMap:
    """The incremental line-marking map in ``map``; segments keyed by integer ids in an R-tree."""

    def __init__(self, config: LineMapConfig | None = None) -> None:
        self.config = config or LineMapConfig()
        self._tracks: dict[int, _Track] = {}
        self._bbox: dict[int, tuple[float, float, float, float]] = {}
        self._index = index.Index(interleaved=True)
        self._next_id = 0
        self._cos_gate = float(np.cos(np.radians(self.config.angle_gate_deg)))

    def __len__(self) -> int:
        return len(self._tracks)

    # index bookkeeping -------------------------------------------------------------------------
    def _padded_bbox(self, track: _Track) -> tuple[float, float, float, float]:
        x0, y0, x1, y1 = track.bbox()
        p = self.config.index_pad
        return (x0 - p, y0 - p, x1 + p, y1 + p)

    def _insert(self, tid: int, track: _Track) -> None:
        bb = self._padded_bbox(track)
        self._tracks[tid] = track
        self._bbox[tid] = bb
        self._index.insert(tid, bb)

    def _delete(self, tid: int) -> None:
        self._index.delete(tid, self._bbox.pop(tid))
        del self._tracks[tid]

    def _replace(self, tid: int, track: _Track) -> None:
        """Store the grown ``track`` under ``tid``; re-index only if it left its indexed box."""
        x0, y0, x1, y1 = track.bbox()
        b = self._bbox[tid]
        if b[0] <= x0 and b[1] <= y0 and b[2] >= x1 and b[3] >= y1:
            self._tracks[tid] = track
        else:
            self._delete(tid)
            self._insert(tid, track)

    def query(self, bbox: tuple[float, float, float, float]) -> list[int]:
        """Ids of map segments whose indexed (padded) bounding box intersects ``bbox`` =
        (xmin, ymin, xmax, ymax) [m]."""
        return sorted(self._index.intersection(bbox))

    def query_brute_force(self, bbox: tuple[float, float, float, float]) -> list[int]:
        """Same answer as ``query`` by scanning every segment (reference for tests)."""
        x0, y0, x1, y1 = bbox
        return sorted(
            i for i, b in self._bbox.items() if b[0] <= x1 and b[2] >= x0 and b[1] <= y1 and b[3] >= y0
        )

    # the update ----------------------------------------------------------------------------------
    def update(self, segments_base: Sequence[LineSegment], pose: Pose2) -> list[int]:
        """Move ``segments_base`` (in ``base_link``, or already in ``map``) into the map with ``pose``
        (base_link in map) and merge each with the map segments it associates with.

        Returns, per input segment, the id of the map segment that now holds it.
        """
        cfg = self.config
        margin = max(cfg.offset_gate, cfg.gap_gate)
        out: list[int] = []
        redirect: dict[int, int] = {}
        for seg in segments_base:
            if seg.frame == "map":
                pts = np.array([seg.p0, seg.p1], dtype=float)
            elif seg.frame == "base_link":
                pts = pose.transform_points(np.array([seg.p0, seg.p1], dtype=float))
            else:
                raise ValueError(f"segment frame {seg.frame!r} is neither 'base_link' nor 'map'")
            if not np.all(np.isfinite(pts)) or np.hypot(*(pts[1] - pts[0])) <= 1e-6:
                out.append(-1)
                continue
            track = _Track.from_points(pts[0], pts[1], seg.width, seg.support, seg.yellow, seg.seen)
            keep = -1
            while True:  # merge until the grown segment associates with nothing more
                x0, y0, x1, y1 = track.bbox()
                cands = [
                    i
                    for i in self._index.intersection((x0 - margin, y0 - margin, x1 + margin, y1 + margin))
                    if i != keep
                ]
                hits = [
                    i
                    for i in sorted(cands)
                    if _gates_pass(track, self._tracks[i], self._cos_gate, cfg.offset_gate, cfg.gap_gate)
                ]
                if not hits:
                    break
                for i in hits:
                    track = track.merged(self._tracks[i])
                if keep >= 0:
                    hits.append(keep)
                keep = min(hits)
                for i in hits:
                    if i != keep:
                        self._delete(i)
                        redirect[i] = keep
                self._replace(keep, track)
            if keep < 0:
                keep = self._next_id
                self._next_id += 1
                self._insert(keep, track)
            out.append(keep)
        # ids merged away later in this update point at their survivor
        for k, v in list(redirect.items()):
            while v in redirect:
                v = redirect[v]
            redirect[k] = v
        return [redirect.get(i, i) for i in out]

    # read-out --------------------------------------------------------------------------------
    def segments(self, min_support: int | None = None) -> list[LineSegment]:
        """Map segments (frame ``map``) with support >= ``min_support`` (config default), by id."""
        ms = self.config.min_support if min_support is None else min_support
        return [t.segment() for _, t in sorted(self._tracks.items()) if t.w >= ms]

    def items(self) -> list[tuple[int, LineSegment]]:
        """(id, segment) pairs of every map segment, by id."""
        return [(i, t.segment()) for i, t in sorted(self._tracks.items())]

    # serialisation ---------------------------------------------------------------------------
    def to_dict(self) -> dict:
        """Plain JSON-able state (config, next id, per segment its running sums)."""
        return {
            "config": asdict(self.config),
            "next_id": self._next_id,
            "segments": [
                {
                    "id": i,
                    "w": t.w,
                    "sm": t.sm.tolist(),
                    "s2": t.s2.tolist(),
                    "sw": t.sw,
                    "lo": t.lo.tolist(),
                    "hi": t.hi.tolist(),
                    "sy": t.sy,
                    "wy": t.wy,
                    "lo_seen": t.lo_seen.tolist(),
                    "hi_seen": t.hi_seen.tolist(),
                }
                for i, t in sorted(self._tracks.items())
            ],
        }

    @classmethod
    def from_dict(cls, data: dict) -> LineMap:
        """Inverse of ``to_dict``; the R-tree is bulk-loaded."""
        m = cls(LineMapConfig(**data["config"]))
        m._next_id = int(data["next_id"])
        for s in data["segments"]:
            t = _Track(
                float(s["w"]),
                np.asarray(s["sm"], float),
                np.asarray(s["s2"], float),
                float(s["sw"]),
                np.asarray(s.get("lo", s.get("ends", [[0.0, 0.0]])[:1]), float).reshape(-1, 2),
                np.asarray(s.get("hi", s.get("ends", [[0.0, 0.0]] * 2)[1:]), float).reshape(-1, 2),
                float(s.get("sy", 0.0)),
                float(s.get("wy", 0.0)),
                np.asarray(s.get("lo_seen", []), float).reshape(-1, 2),
                np.asarray(s.get("hi_seen", []), float).reshape(-1, 2),
            )
            m._tracks[int(s["id"])] = t
            m._bbox[int(s["id"])] = m._padded_bbox(t)
        m._index = _bulk_index(m._bbox.items())
        return m


@dataclass(frozen=True)
class BridgeConfig:
    """Joining collinear pieces of one painted line across a stretch hidden behind vehicles
    (:func:`bridge_hidden_gaps`).

    max_gap [m]: longest gap bridged (about one parked car's length plus margin).
    angle_deg [deg]: largest direction difference of the two pieces (a loose pre-gate: a 1 m piece's
        direction is good to a few degrees; the offset gate is the tight one).
    offset [m]: largest distance of the shorter piece's ends from the longer piece's line (double lines
        are 0.35 m apart by default, so they never join; on a 5 m piece it allows 1.6°).
    near [m]: a point of the gap counts as hidden when a vehicle footprint lies within this distance.
    hidden_frac: share of the gap's points (every ``step`` m) that must be hidden.
    min_piece [m]: the longer piece must be at least this long (its line is the one the other must lie
        on: a short piece has no reliable direction of its own); min_short [m]: the shorter piece must be
        at least this long (the end of a separator seen beyond a car is often no more than that).
    end_reach [m]: an end this far short of a line it runs towards is carried on to it where vehicles
        hide the stretch between (:func:`extend_hidden_ends`), if both lines are at least end_min_length
        [m] long (stall lines: a separator, a back line; not the short pieces seen on a car).
    """

    max_gap: float = 6.0
    angle_deg: float = 5.0
    offset: float = 0.07
    near: float = 1.0
    hidden_frac: float = 0.6
    min_piece: float = 0.8
    min_short: float = 0.4
    step: float = 0.25
    end_reach: float = 1.5
    end_min_length: float = 3.0

    def __post_init__(self) -> None:
        bad = {
            k: v
            for k, v in (
                ("min_short", self.min_short),
                ("end_reach", self.end_reach),
                ("end_min_length", self.end_min_length),
            )
            if not v >= 0.0
        }
        if bad or not self.min_piece >= self.min_short:
            raise ValueError(
                f"bad hidden-gap config: min_short={self.min_short}, min_piece={self.min_piece}, "
                f"end_reach={self.end_reach}, end_min_length={self.end_min_length} (each >= 0, "
                "min_short <= min_piece)"
            )


def _along_to_lines(e, w, p0, u, nrm, crossing):
    """From point ``e`` along unit ``w``: the distance [m] to each line's centre line, the point where it
    is met and that point's position along the line (from its p0), and where that is defined (``crossing``:
    the lines that cross ``w`` at all; not parallel to it)."""
    den = nrm @ w
    ok = crossing & (np.abs(den) > 1e-9)
    x = np.where(ok, ((p0 - e) * nrm).sum(axis=1) / np.where(ok, den, 1.0), 0.0)
    at = e + x[:, None] * w
    return x, at, ((at - p0) * u).sum(axis=1), ok


def bridge_hidden_gaps(
    segments: Sequence[LineSegment], occluders: Sequence[np.ndarray], config: BridgeConfig = BridgeConfig()
) -> list[LineSegment]:
    """``segments`` with collinear pieces of one line joined across gaps that vehicles hide.

    A camera on the aisle sees a row's back line, and a parallel row's kerb-side line, only between the
    parked cars; the line map then holds it as pieces. Two pieces are joined when they are collinear
    (``config`` gates), a gap of at most ``max_gap`` separates them, and most of that gap lies within
    ``near`` of a vehicle footprint (``occluders``: (K,2) polygons [m] in the segments' frame). A gap with
    no vehicle beside it (an aisle between two rows, a line that really ends) is kept. Joined pieces
    become one segment as the map merges observations (support-weighted, spanning all of them); pieces
    shorter than ``min_piece`` only lengthen it, along the line of the others.
    Segments that join nothing come back unchanged, in their order; each joined group takes the place of
    its first member.
    """
    segs = list(segments)
    polys = [np.asarray(p, dtype=float).reshape(-1, 2) for p in occluders]
    polys = [p for p in polys if len(p) >= 3]
    if len(segs) < 2 or not polys:
        return segs
    c = config
    p0, p1, length, d, _ = segment_arrays(segs)
    ok = length >= c.min_short
    hidden = shapely.union_all(shapely.polygons(polys))
    lines = shapely.linestrings(np.stack([p0, p1], axis=1))
    tree = shapely.STRtree(lines)
    ii, jj = tree.query(lines, predicate="dwithin", distance=c.max_gap)
    cos_gate = np.cos(np.radians(c.angle_deg))
    edges: list[tuple[int, int]] = []
    for i, j in zip(ii.tolist(), jj.tolist()):
        if i >= j or not (ok[i] and ok[j]) or abs(float(d[i] @ d[j])) < cos_gate:
            continue
        r, o = (i, j) if length[i] >= length[j] else (j, i)
        if length[r] < c.min_piece:
            continue
        u = d[r]
        n = np.array([-u[1], u[0]])
        ends_o = np.array([p0[o], p1[o]])
        if np.abs((ends_o - p0[r]) @ n).max() > c.offset:
            continue
        tr = np.sort([0.0, length[r]])
        to = np.sort((ends_o - p0[r]) @ u)
        lo, hi = (tr[1], to[0]) if to[0] >= tr[1] else (to[1], tr[0])
        gap = hi - lo
        if not (0.0 < gap <= c.max_gap):
            continue
        t = np.linspace(lo, hi, max(2, int(np.ceil(gap / c.step)) + 1))
        pts = shapely.points(p0[r] + t[:, None] * u)
        if shapely.dwithin(pts, hidden, c.near).mean() >= c.hidden_frac:
            edges.append((o, r))
    label = components(len(segs), edges)
    groups: dict[int, list[int]] = {}
    for k in range(len(segs)):
        groups.setdefault(int(label[k]), []).append(k)
    out = []
    for k in range(len(segs)):
        g = groups[int(label[k])]
        if g[0] != k:
            continue
        if len(g) == 1:
            out.append(segs[k])
            continue
        # short pieces lengthen the line but do not turn it: their own direction is not reliable
        joined = _joined([segs[m] for m in g if length[m] >= c.min_piece])
        a, b = np.asarray(joined.p0, float), np.asarray(joined.p1, float)
        u = (b - a) / max(float(np.linalg.norm(b - a)), 1e-12)
        t = [(np.array(q) - a) @ u for m in g for q in (segs[m].p0, segs[m].p1)]
        lo, hi = min(min(t), 0.0), max(max(t), float((b - a) @ u))
        out.append(replace(joined, p0=tuple(map(float, a + lo * u)), p1=tuple(map(float, a + hi * u))))
    return out


def extend_hidden_ends(
    segments: Sequence[LineSegment], occluders: Sequence[np.ndarray], config: BridgeConfig = BridgeConfig()
) -> list[LineSegment]:
    """``segments`` with each end that stops short of a line it runs towards (ahead along its own line, at
    most ``end_reach`` from that line's centre line, crossing it at 30° or more within its extent; both
    lines at least ``end_min_length`` long) carried on to that line where vehicles hide the stretch
    between (``near`` / ``hidden_frac`` as for :func:`bridge_hidden_gaps`).

    A car parked in a stall hides the last metre of the separator beside it, where it meets the back
    line, from every view the aisle gives; the map's line then ends where the car's body began. Stall
    lines meet the line they run into, so the end is carried on to it. An end with no vehicle beside the
    gap (paint that stops short, a line across the aisle) is kept."""
    segs = list(segments)
    polys = [np.asarray(p, dtype=float).reshape(-1, 2) for p in occluders]
    polys = [p for p in polys if len(p) >= 3]
    c = config
    if len(segs) < 2 or not polys or c.end_reach <= 0.0:
        return segs
    hidden = shapely.union_all(shapely.polygons(polys))
    p0, p1, length, u, nrm = segment_arrays(segs)
    length = np.maximum(length, 1e-9)
    sin_min = np.sin(np.radians(30.0))
    out = []
    for i, sg in enumerate(segs):
        new = [p0[i].copy(), p1[i].copy()]
        if length[i] < c.end_min_length:
            out.append(sg)
            continue
        cross = np.abs(u[i, 0] * u[:, 1] - u[i, 1] * u[:, 0])
        for k, e in enumerate((p0[i], p1[i])):
            w = -u[i] if k == 0 else u[i]  # outwards from this end
            x, hit, t, ok = _along_to_lines(
                e, w, p0, u, nrm, (cross >= sin_min) & (length >= c.end_min_length)
            )
            ok &= (x > 0.0) & (x <= c.end_reach) & (t >= 0.0) & (t <= length)
            ok[i] = False
            if not ok.any():
                continue
            m = int(np.argmin(np.where(ok, x, np.inf)))
            pts = shapely.points(
                e + np.linspace(0.0, x[m], max(2, int(np.ceil(x[m] / c.step)) + 1))[:, None] * w
            )
            if shapely.dwithin(pts, hidden, c.near).mean() >= c.hidden_frac:
                new[k] = hit[m]
        out.append(
            replace(sg, p0=(float(new[0][0]), float(new[0][1])), p1=(float(new[1][0]), float(new[1][1])))
        )
    return out


@dataclass(frozen=True)
class UnderVehicleConfig:
    """Map segments that a mapped vehicle covers (:func:`drop_under_vehicles`).

    shrink [m]: the footprint is shrunk by this much first (its sides are good to about 0.1 m, and real
    lines run 0.3–0.5 m beside a parked car); min_inside: share of the segment's length inside it;
    angle_deg [deg]: the segment runs along the vehicle's long axis within this; max_length /
    max_width [m]: larger boxes are not one car (two merged) and cover nothing.
    """

    shrink: float = 0.1
    min_inside: float = 0.9
    angle_deg: float = 10.0
    max_length: float = 5.6
    max_width: float = 2.3


def drop_under_vehicles(
    segments: Sequence[LineSegment],
    vehicles: Sequence[np.ndarray],
    config: UnderVehicleConfig = UnderVehicleConfig(),
) -> list[LineSegment]:
    """``segments`` less those lying inside a mapped car's footprint along its long axis.

    Paint under a parked car cannot be seen, so a "line" mapped there is the car itself: the segmenter
    takes the bright strip along a car's lower edge for paint, and IPM puts it inside the footprint.
    ``vehicles``: (4,2) footprint corners [m] in the segments' frame, in order around the box.
    """
    c = config
    boxes = []
    for v in vehicles:
        q = np.asarray(v, dtype=float).reshape(-1, 2)[:4]
        if len(q) < 4:
            continue
        e = np.linalg.norm(q[[1, 2]] - q[[0, 1]], axis=1)
        if e.max() > c.max_length or e.min() > c.max_width or e.min() <= 2 * c.shrink:
            continue
        axis = q[1] - q[0] if e[0] >= e[1] else q[2] - q[1]
        boxes.append((shapely.Polygon(q).buffer(-c.shrink, join_style="mitre"), axis / np.linalg.norm(axis)))
    if not boxes:
        return list(segments)
    tree = shapely.STRtree([b for b, _ in boxes])
    cos_gate = np.cos(np.radians(c.angle_deg))
    out = []
    for s in segments:
        line = shapely.LineString([s.p0, s.p1])
        u = (np.subtract(s.p1, s.p0) / s.length) if s.length > 0 else np.zeros(2)
        inside = sum(
            line.intersection(boxes[i][0]).length
            for i in tree.query(line, predicate="intersects")
            if abs(float(u @ boxes[i][1])) >= cos_gate
        )
        if s.length == 0 or inside < c.min_inside * s.length:
            out.append(s)
    return out


@dataclass(frozen=True)
class PairBlurConfig:
    """A map line between the two lines of a double line is their blur (:func:`drop_pair_blurs`).
    max_offset [m]: the farthest each of the pair may lie from it (half the widest double line's spacing;
    well under the spacing of hatching, whose inner stripes also have a stripe each side; 0: keep every
    line); angle_deg [deg]: how far from parallel the three may be; cover: the share of the line's length
    each of the pair must run beside it."""

    max_offset: float = 0.3
    angle_deg: float = 5.0
    cover: float = 0.8

    def __post_init__(self) -> None:
        if not (self.max_offset >= 0.0 and 0.0 < self.angle_deg < 45.0 and 0.0 < self.cover <= 1.0):
            raise ValueError(
                f"bad pair blur config: max_offset={self.max_offset}, angle_deg={self.angle_deg}, "
                f"cover={self.cover}"
            )


@dataclass(frozen=True)
class CoveredConfig:
    """A short map line that lies along longer ones all its length is a piece of their paint
    (:func:`drop_covered`). max_length [m]: lines this long or longer are kept (0: keep every line);
    near [m]: how far each point of it may lie from the longer lines; min_other [m]: the length of a line
    that can cover another."""

    max_length: float = 2.0
    near: float = 0.3
    min_other: float = 2.5

    def __post_init__(self) -> None:
        if not (self.max_length >= 0.0 and self.near >= 0.0 and self.min_other >= self.max_length):
            raise ValueError(
                f"bad covered-line config: max_length={self.max_length}, near={self.near}, "
                f"min_other={self.min_other} (min_other must be at least max_length)"
            )


def drop_covered(
    segments: Sequence[LineSegment], config: CoveredConfig = CoveredConfig()
) -> list[LineSegment]:
    """``segments`` less each line shorter than ``max_length`` whose every point lies within ``near`` of a
    line at least ``min_other`` long.

    Where lines meet, a frame's mask holds a blob of their paint, and the line fit gives short pieces
    through it in several directions; the map keeps those beside the lines themselves, a dozen crumbs at
    a herringbone row's junction. Each is a piece of paint the longer lines already map. Short painted
    lines of their own (a parallel tick, a stub) leave the lines they meet, so some of their length lies
    farther away."""
    segs = list(segments)
    c = config
    if c.max_length <= 0.0 or len(segs) < 2:
        return segs
    p0, p1, length, _, _ = segment_arrays(segs)
    long_ = length >= c.min_other
    if not long_.any():
        return segs
    cover = shapely.union_all(shapely.linestrings(np.stack([p0[long_], p1[long_]], axis=1)))
    out = []
    for k, sg in enumerate(segs):
        if length[k] < c.max_length:
            pts = shapely.points(p0[k] + np.linspace(0.0, 1.0, 6)[:, None] * (p1[k] - p0[k]))
            if float(shapely.distance(pts, cover).max()) <= c.near:
                continue
        out.append(sg)
    return out


_SAME_LINE = 0.03
"""[m] a line whose ends lie this close to another's centre line is that line, not its neighbour"""


def drop_pair_blurs(
    segments: Sequence[LineSegment], config: PairBlurConfig = PairBlurConfig()
) -> list[LineSegment]:
    """``segments`` less each line that runs between two parallel lines, one on each side and each within
    ``max_offset`` of it along ``cover`` of its length: the blur of a double line (two lines 0.1–0.6 m
    apart), which frames too far away to resolve the pair see as one line half-way between them. Painted
    lines are not laid that close on both sides of a third."""
    segs = list(segments)
    c = config
    if c.max_offset <= 0.0 or len(segs) < 3:
        return segs
    p0, p1, length, u, _ = segment_arrays(segs)
    cos_gate = np.cos(np.radians(c.angle_deg))
    out = []
    for i, sg in enumerate(segs):
        if length[i] <= 1e-9:
            out.append(sg)
            continue
        n = np.array([-u[i, 1], u[i, 0]])
        da, db = (p0 - p0[i]) @ n, (p1 - p0[i]) @ n  # the others' ends across line i
        ta, tb = (p0 - p0[i]) @ u[i], (p1 - p0[i]) @ u[i]  # and along it
        beside = np.minimum(np.maximum(ta, tb), length[i]) - np.maximum(np.minimum(ta, tb), 0.0)
        near = (
            (np.abs(u @ u[i]) >= cos_gate)
            & (length > 1e-9)
            & (np.abs(da) <= c.max_offset)
            & (np.abs(db) <= c.max_offset)
            & (np.sign(da) == np.sign(db))
            & (np.minimum(np.abs(da), np.abs(db)) > _SAME_LINE)
            & (beside >= c.cover * length[i])
        )
        near[i] = False
        side = np.sign(da[near])
        if (side > 0).any() and (side < 0).any():
            continue  # a double line's blur
        out.append(sg)
    return out


@dataclass(frozen=True)
class JunctionConfig:
    """Map line ends at the line they run into (:func:`snap_ends`). reach [m]: how far an end may lie
    past (or short of) the other line's centre line, beyond its half-width, and still be its junction;
    angle_deg [deg]: the smallest crossing angle of a junction. An end that runs on past a junction by up
    to overshoot [m], where another line leaves it (an end within meet [m]) at diverge_deg (min, max) [deg]
    to this one, is cut back to it (:func:`trim_overshoots`); both other lines are at least min_length [m]
    long (stall lines, not the short pieces a junction's paint also gives)."""

    reach: float = 0.15
    angle_deg: float = 30.0
    overshoot: float = 2.5
    diverge_deg: tuple[float, float] = (10.0, 45.0)
    meet: float = 0.4
    min_length: float = 2.0

    def __post_init__(self) -> None:
        lo, hi = self.diverge_deg
        if not (
            self.overshoot >= 0.0 and self.meet >= 0.0 and self.min_length >= 0.0 and 0.0 <= lo < hi <= 90.0
        ):
            raise ValueError(
                f"bad junction config: overshoot={self.overshoot}, meet={self.meet}, "
                f"min_length={self.min_length}, diverge_deg={self.diverge_deg} (each >= 0; diverge_deg "
                "(min, max) with 0 <= min < max <= 90)"
            )


def trim_overshoots(
    segments: Sequence[LineSegment], config: JunctionConfig = JunctionConfig()
) -> list[LineSegment]:
    """``segments`` with each end that runs on past a line it crosses by more than ``reach`` (beyond that
    line's half-width) and at most ``overshoot`` cut back to that line's centre line, where another line
    leaves the junction on that side at ``diverge_deg`` to it (an end within ``meet`` of the crossing).

    Where two lines leave a back or edge line from one point (the separators of a herringbone double row,
    an angled separator starting where a parallel tick ends), the first metre of the other line's paint
    lies within a pixel or two of this line's extension: the fit runs on through the junction along it.
    The shallower the divergence, the farther the fit runs on: 1 m at 30°, over 2 m at 20°. Painted lines
    that really run on through a line (a separator through a back line, a tick through the middle line of
    two parallel rows) do so by a stall's width or depth, and no line leaves their crossing at a shallow
    angle: the lines they cross are square to them. Tests use the untrimmed input only."""
    segs = list(segments)
    if len(segs) < 3:
        return segs
    c = config
    p0, p1, length, u, nrm = segment_arrays(segs)
    length = np.maximum(length, 1e-9)
    half = np.array([sg.width for sg in segs]) / 2
    sin_min = np.sin(np.radians(c.angle_deg))
    cos_lo, cos_hi = np.cos(np.radians(c.diverge_deg[1])), np.cos(np.radians(c.diverge_deg[0]))
    out = []
    for i, sg in enumerate(segs):
        new = [p0[i].copy(), p1[i].copy()]
        cross = np.abs(u[i, 0] * u[:, 1] - u[i, 1] * u[:, 0])
        for k, e in enumerate((p0[i], p1[i])):
            inward = u[i] if k == 0 else -u[i]  # from this end into the line
            # where line i's centre line crosses each other line's, as a distance back from the end
            back, at, t, ok = _along_to_lines(e, inward, p0, u, nrm, cross >= sin_min)
            ok &= (back > half + c.reach) & (back <= c.overshoot) & (back < 0.5 * length[i])
            ok &= (t >= -c.reach) & (t <= length + c.reach) & (length >= c.min_length)
            ok[i] = False
            best = None
            for m in np.nonzero(ok)[0]:
                x = at[m]
                side = (e - x) @ nrm[m]  # the overshoot's side of line m
                # a line that leaves x on that side, diverging from line i: it passes within meet of x
                # (it may run on through the junction itself) and its far end lies on that side
                w = x - p0
                near = p0 + np.clip((w * u).sum(axis=1), 0.0, length)[:, None] * u
                q0, q1 = (p0 - x) @ nrm[m], (p1 - x) @ nrm[m]
                far = np.where(np.abs(q0) > np.abs(q1), q0, q1)
                leaves = (
                    (np.linalg.norm(near - x, axis=1) <= c.meet)
                    & (np.sign(far) == np.sign(side))
                    & (np.abs(u @ u[i]) >= cos_lo)
                    & (np.abs(u @ u[i]) <= cos_hi)
                    & (length >= c.min_length)
                )
                leaves[[i, m]] = False
                if leaves.any() and (best is None or back[m] < best[0]):
                    best = (back[m], x)
            if best is not None:
                new[k] = best[1]
        out.append(
            replace(sg, p0=(float(new[0][0]), float(new[0][1])), p1=(float(new[1][0]), float(new[1][1])))
        )
    return out


def snap_ends(
    segments: Sequence[LineSegment], config: JunctionConfig = JunctionConfig()
) -> list[LineSegment]:
    """``segments`` with each end that lies at another line (within its half-width plus ``reach`` of its
    centre line, and within its extent) moved along its own line onto that line's centre line.

    Painted stall lines meet the back, end or edge line at its centre line (as layouts, and the ground
    truth, draw them). Seen from the aisle, a separator's far end runs into the back line's paint and on
    by up to a pixel's footprint (0.1–0.2 m at 7 m); each frame's lines are snapped where both were seen
    (``perception.clustering.snap_junctions``), the map's where the back line was seen from another
    view. Ends that stop short of the line by up to ``reach`` (paint worn at the corner) are moved on to
    it. All tests use the unsnapped input, so the result does not depend on the order of ``segments``."""
    segs = list(segments)
    if len(segs) < 2:
        return segs
    p0, p1, length, u, nrm = segment_arrays(segs)
    length = np.maximum(length, 1e-9)
    half = np.array([sg.width for sg in segs]) / 2
    r = config.reach
    sin_min = np.sin(np.radians(config.angle_deg))
    out = []
    for i, sg in enumerate(segs):
        new = [p0[i].copy(), p1[i].copy()]
        for k, e in enumerate((p0[i], p1[i])):
            d = e - p0
            t, s_ = (d * u).sum(axis=1), (d * nrm).sum(axis=1)
            cross = np.abs(u[i, 0] * u[:, 1] - u[i, 1] * u[:, 0])
            near = (np.abs(s_) <= half + r) & (t >= -r) & (t <= length + r) & (cross >= sin_min)
            near[i] = False
            if not near.any():
                continue
            x = -s_[near] / (nrm[near] @ u[i])  # along line i to the other's centre line
            ok = np.abs(x) <= (half[near] + r) / cross[near]
            if ok.any():
                new[k] = e + x[int(np.argmin(np.where(ok, np.abs(x), np.inf)))] * u[i]
        if np.linalg.norm(new[1] - new[0]) < 0.5 * length[i]:
            new = [p0[i], p1[i]]  # a short piece lying across another line is no junction of it
        out.append(
            replace(sg, p0=(float(new[0][0]), float(new[0][1])), p1=(float(new[1][0]), float(new[1][1])))
        )
    return out


def _joined(pieces: Sequence[LineSegment]) -> LineSegment:
    """One segment from ``pieces`` merged as the map merges observations (:meth:`_Track.merged`: support-
    weighted line, spanning all their endpoints, summed support)."""
    tracks = [
        _Track.from_points(np.asarray(s.p0, float), np.asarray(s.p1, float), s.width, s.support, s.yellow)
        for s in pieces
    ]
    merged = tracks[0]
    for t in tracks[1:]:
        merged = merged.merged(t)
    return merged.segment()


def _bulk_index(items: Iterable[tuple[int, tuple[float, float, float, float]]]) -> index.Index:
    items = list(items)
    if not items:
        return index.Index(interleaved=True)
    return index.Index(((i, bb, None) for i, bb in items), interleaved=True)


def bench_line_map(
    sizes: Sequence[int] = (100, 1_000, 10_000, 100_000),
    n_updates: int = 300,
    rng: np.random.Generator | None = None,
) -> dict:
    """Mapping update cost against map size (a benchmark, not a test).

    For each size N a map of N separate segments (a grid of 2 m dashes, 3 m apart) is bulk-loaded,
    then ``n_updates`` updates of 4 noisy observations each (half of them re-observing mapped
    segments, half new) are timed. Returns per size the mean cost per update [s] and the log-log slope
    of cost against N (target <= 0.3).
    """
    rng = rng or np.random.default_rng(0)
    per_update: dict[int, float] = {}
    for n in sizes:
        side = int(np.ceil(np.sqrt(n)))
        ij = np.array([(k // side, k % side) for k in range(n)], dtype=float)
        tracks = {}
        for k, (i, j) in enumerate(ij):
            p0 = np.array([3.0 * i, 3.0 * j])
            tracks[k] = _Track.from_points(p0, p0 + (2.0, 0.0), 0.1, 1)
        m = LineMap()
        m._tracks = tracks
        m._bbox = {k: m._padded_bbox(t) for k, t in tracks.items()}
        m._index = _bulk_index(m._bbox.items())
        m._next_id = n
        extent = 3.0 * side
        batches = []
        for u in range(n_updates):
            segs = []
            for _ in range(4):
                if u % 2 == 0:  # re-observe a mapped dash
                    k = int(rng.integers(n))
                    p0 = np.array([3.0 * ij[k, 0], 3.0 * ij[k, 1]]) + rng.normal(0, 0.02, 2)
                    p1 = p0 + (2.0, 0.0) + rng.normal(0, 0.02, 2)
                else:  # something new, between the dashes
                    p0 = rng.uniform(0, extent, 2) + (0.0, 1.5)
                    p1 = p0 + (0.0, 1.0)
                segs.append(LineSegment(tuple(p0), tuple(p1), frame="map"))
            batches.append(segs)
        t0 = time.perf_counter()
        for segs in batches:
            m.update(segs, Pose2())
        per_update[n] = (time.perf_counter() - t0) / n_updates
    ns = np.array(sorted(per_update), dtype=float)
    cost = np.array([per_update[int(k)] for k in ns])
    slope = float(np.polyfit(np.log(ns), np.log(cost), 1)[0]) if len(ns) > 1 else float("nan")
    return {
        "sizes": [int(k) for k in ns],
        "seconds_per_update": cost.tolist(),
        "loglog_slope": slope,
        "target_slope": 0.3,
        "ok": bool(slope <= 0.3),
    }
