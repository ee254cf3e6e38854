"""Patrol route proposal: pass every spot entrance, along the aisles, with turns an Ackermann robot makes.

A route is a sequence of straight *passes* (one per row: the row's entrance line moved ``offset`` into
the aisle, so a forward-down camera sees each stall from ~``offset`` metres; plus transit passes the
caller adds) joined by Dubins curves of radius ``radius`` (forward driving only, curvature ≤ 1/radius),
closed back to the start. Every connection is the shortest Dubins word whose samples keep
``clearance`` from obstacles (vehicles, structure) and from the paved edge, and 0.5 m from stall
polygons (the robot stays in the aisles); pass ends may be extended, or trimmed (a row pass by its
``slack``, the lead beyond its row's entrances; a transit pass by more) to make a connection feasible.
Where no single Dubins curve joins two passes (an island or a kerb in the way), the connection goes
through one waypoint pose of a grid over the free space around them (two Dubins curves). When even
that fails, the error names the obstacles and the gap between them that is too narrow for the turn.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from perception.geometry import Pose2, drop_repeated_points
from robot.config import ConfigError

KEEP_OUT_CLEARANCE = 0.5
"""[m] route to stall polygons"""
FINE_STEP = 0.05
"""[m] sampling of the final curves before resampling to the waypoint spacing"""


@dataclass(frozen=True)
class Pass:
    """A straight drive p0 → p1 [m, map]; ``transit`` passes may be shortened at either end, row passes
    by up to ``slack`` [m] (the lead beyond the first and last entrance)."""

    p0: tuple[float, float]
    p1: tuple[float, float]
    transit: bool = False
    slack: float = 0.0

    @property
    def yaw(self) -> float:
        return math.atan2(self.p1[1] - self.p0[1], self.p1[0] - self.p0[0])

    @property
    def length(self) -> float:
        return math.hypot(self.p1[0] - self.p0[0], self.p1[1] - self.p0[1])

    def extended(self, d0: float, d1: float) -> Pass:
        """Longer by ``d0`` before p0 and ``d1`` after p1 [m] (negative: shorter)."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return Pass(
            (self.p0[0] - d0 * c, self.p0[1] - d0 * s),
            (self.p1[0] + d1 * c, self.p1[1] + d1 * s),
            self.transit,
            self.slack,
        )


def row_passes(spots, offset: float, lead: float = 1.0) -> list[Pass]:
    """One pass per row, south to north, alternating east/west, starting eastwards.

    The lane is each row's entrance line shifted ``offset`` [m] out of the stalls, covering all the row's
    entrances plus ``lead`` [m] at both ends.
    """
    rows: dict[int, list] = {}
    for s in spots:
        rows.setdefault(s.row, []).append(s)
    lanes = []
    for _, ss in sorted(rows.items()):
        e = np.vstack([s.entrance for s in ss])
        d = ss[0].entrance[1] - ss[0].entrance[0]
        d = d / np.linalg.norm(d)
        if d[0] < 0:
            d = -d
        n = np.array([-d[1], d[0]])
        if n @ ss[0].axis > 0:
            n = -n
        t = e @ d
        base = e[0] - (e[0] @ d) * d
        a = base + (t.min() - lead) * d + offset * n
        b = base + (t.max() + lead) * d + offset * n
        lanes.append((float((a + b)[1] / 2), (float(a[0]), float(a[1])), (float(b[0]), float(b[1]))))
    lanes.sort(key=lambda x: x[0])
    return [
        Pass(a, b, slack=lead) if k % 2 == 0 else Pass(b, a, slack=lead) for k, (_, a, b) in enumerate(lanes)
    ]


# --------------------------------------------------------------------------------------------- Dubins
def _mod2pi(a: float) -> float:
    return a % (2 * math.pi)


def dubins_words(
    q0: tuple[float, float, float], q1: tuple[float, float, float], r: float
) -> list[tuple[str, tuple[float, float, float]]]:
    """All feasible Dubins words from pose q0 to q1 (x, y, yaw) with radius r, shortest first.

    Each entry is (word, (t, p, q)) with segment lengths normalised by r (multiply by r for metres).
    """
    dx, dy = q1[0] - q0[0], q1[1] - q0[1]
    d = math.hypot(dx, dy) / r
    th = _mod2pi(math.atan2(dy, dx))
    al, be = _mod2pi(q0[2] - th), _mod2pi(q1[2] - th)
    sa, sb, ca, cb = math.sin(al), math.sin(be), math.cos(al), math.cos(be)
    cab = math.cos(al - be)
    out = []
    p2 = 2 + d * d - 2 * cab + 2 * d * (sa - sb)  # LSL
    if p2 >= 0:
        t1 = math.atan2(cb - ca, d + sa - sb)
        out.append(("LSL", (_mod2pi(t1 - al), math.sqrt(p2), _mod2pi(be - t1))))
    p2 = 2 + d * d - 2 * cab + 2 * d * (sb - sa)  # RSR
    if p2 >= 0:
        t1 = math.atan2(ca - cb, d - sa + sb)
        out.append(("RSR", (_mod2pi(al - t1), math.sqrt(p2), _mod2pi(t1 - be))))
    p2 = -2 + d * d + 2 * cab + 2 * d * (sa + sb)  # LSR
    if p2 >= 0:
        p = math.sqrt(p2)
        t0 = math.atan2(-ca - cb, d + sa + sb) - math.atan2(-2.0, p)
        out.append(("LSR", (_mod2pi(t0 - al), p, _mod2pi(t0 - be))))
    p2 = -2 + d * d + 2 * cab - 2 * d * (sa + sb)  # RSL
    if p2 >= 0:
        p = math.sqrt(p2)
        t0 = math.atan2(ca + cb, d - sa - sb) - math.atan2(2.0, p)
        out.append(("RSL", (_mod2pi(al - t0), p, _mod2pi(be - t0))))
    c = (6 - d * d + 2 * cab + 2 * d * (sa - sb)) / 8  # RLR
    if abs(c) <= 1:
        phi = math.atan2(ca - cb, d - sa + sb)
        p = _mod2pi(2 * math.pi - math.acos(c))
        t = _mod2pi(al - phi + _mod2pi(p / 2))
        out.append(("RLR", (t, p, _mod2pi(al - be - t + _mod2pi(p)))))
    c = (6 - d * d + 2 * cab + 2 * d * (sb - sa)) / 8  # LRL
    if abs(c) <= 1:
        phi = math.atan2(ca - cb, d + sa - sb)
        p = _mod2pi(2 * math.pi - math.acos(c))
        t = _mod2pi(-al - phi + p / 2)
        out.append(("LRL", (t, p, _mod2pi(_mod2pi(be) - al - t + _mod2pi(p)))))
    out.sort(key=lambda w: sum(w[1]))
    return out


def sample_dubins(q0: tuple[float, float, float], word: str, lengths, r: float, step: float) -> np.ndarray:
    """(N,3) poses along a Dubins word, spacing ≤ ``step`` [m], first = q0, last = the word's end."""
    x, y, th = q0
    pts = [(x, y, th)]
    for seg, ln in zip(word, lengths):
        L = ln * r
        if L <= 1e-12:
            continue
        n = max(1, int(math.ceil(L / step)))
        x0, y0, th0 = x, y, th
        for i in range(1, n + 1):
            s = L * i / n
            if seg == "S":
                x, y, th = x0 + s * math.cos(th0), y0 + s * math.sin(th0), th0
            else:
                k = 1.0 if seg == "L" else -1.0
                th = th0 + k * s / r
                x = x0 + k * r * (math.sin(th) - math.sin(th0))
                y = y0 - k * r * (math.cos(th) - math.cos(th0))
            pts.append((x, y, th))
    return np.array(pts)


def _straight(a, b, step: float) -> np.ndarray:
    a, b = np.asarray(a, float), np.asarray(b, float)
    n = max(1, int(math.ceil(np.linalg.norm(b - a) / step)))
    return a + (b - a) * (np.arange(n + 1)[:, None] / n)


# --------------------------------------------------------------------------------------------- planner
class _Checker:
    def __init__(self, obstacles, keep_out, bounds, clearance: float, names=None):
        from shapely.geometry import Polygon, box
        from shapely.ops import unary_union

        self.polys = [Polygon(o) for o in obstacles]
        self.names = list(names) if names is not None else [f"obstacle {k}" for k in range(len(self.polys))]
        self.obst = unary_union(self.polys) if obstacles else None
        self.keep = unary_union([Polygon(k) for k in keep_out]) if keep_out else None
        x0, y0, x1, y1 = bounds
        self.bounds = bounds
        self.inside = box(x0 + clearance, y0 + clearance, x1 - clearance, y1 - clearance)
        self.clearance = clearance

    def nearest(self, xy: np.ndarray) -> tuple[str, float]:
        """The obstacle (or "the paved edge") nearest a path (N,2) [m] and its distance."""
        from shapely.geometry import LineString, Point

        g = LineString(xy) if len(xy) > 1 else Point(xy[0])
        best = ("the paved edge", float(self.inside.exterior.distance(g)) + self.clearance)
        for name, p in zip(self.names, self.polys):
            d = float(p.distance(g))
            if d < best[1]:
                best = (name, d)
        return best

    def narrowest_gap(self, a: np.ndarray, b: np.ndarray, reach: float) -> tuple[float, str, str] | None:
        """The narrowest gap [m] between two obstacles (or an obstacle and the paved edge) within
        ``reach`` of the segment a–b, and their names."""
        from shapely.geometry import LineString, box

        zone = LineString([a, b]).buffer(reach)
        near = [(n, p) for n, p in zip(self.names, self.polys) if p.intersects(zone)]
        x0, y0, x1, y1 = self.bounds
        corners = list(box(x0, y0, x1, y1).exterior.coords)
        sides = [LineString(corners[k : k + 2]) for k in range(4)]
        best = None
        for k, (n, p) in enumerate(near):
            others = [(m, q) for m, q in near[k + 1 :]] + [("the paved edge", e) for e in sides]
            for m, q in others:
                d = float(p.distance(q))
                if d > 1e-6 and q.intersects(zone) and (best is None or d < best[0]):
                    best = (d, n, m)
        return best

    def ok(self, xy: np.ndarray) -> bool:
        from shapely.geometry import LineString, Point

        g = LineString(xy) if len(xy) > 1 else Point(xy[0])
        if not self.inside.covers(g):
            return False
        if self.obst is not None and g.distance(self.obst) < self.clearance:
            return False
        return not (self.keep is not None and g.distance(self.keep) < KEEP_OUT_CLEARANCE)


_EXT_ROW = (0.0, 1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 11.0, 15.0, 20.0, 30.0)
_EXT_TRANSIT = (0.0, -2.0, -4.0, -6.0, -8.0, -12.0, 1.0, 2.0)


def _trims(p: Pass) -> tuple[float, ...]:
    return tuple(-p.slack * f for f in (0.5, 1.0)) if not p.transit and p.slack > 0 else ()


def _dubins_ok(q0, q1, chk: _Checker, r: float, step: float) -> np.ndarray | None:
    """The (N,2) finely sampled shortest collision-free Dubins curve q0 → q1, or None."""
    for word, lengths in dubins_words(q0, q1, r):
        if chk.ok(sample_dubins(q0, word, lengths, r, step)[:, :2]):
            return sample_dubins(q0, word, lengths, r, FINE_STEP)[:, :2]
    return None


def _ends(a: Pass, b: Pass, chk: _Checker, step: float):
    """The feasible (a', b') extension pairs of a's end and b's start, least change first (a row pass's
    trims by its slack after all its extensions)."""
    ext_a = _EXT_TRANSIT if a.transit else _EXT_ROW
    ext_b = _EXT_TRANSIT if b.transit else _EXT_ROW
    combos = sorted(((ea, eb) for ea in ext_a for eb in ext_b), key=lambda e: (abs(e[0]) + abs(e[1]), e))
    trimmed = [(ea, eb) for ea in ext_a + _trims(a) for eb in ext_b + _trims(b) if (ea, eb) not in combos]
    for ea, eb in combos + sorted(trimmed, key=lambda e: (abs(e[0]) + abs(e[1]), e)):
        if (a.transit and a.length + ea < 1.0) or (b.transit and b.length + eb < 1.0):
            continue
        a2, b2 = a.extended(0.0, ea), b.extended(eb, 0.0)
        if ea >= 0 and not chk.ok(_straight(a.p1, a2.p1, step)):
            continue
        if eb >= 0 and not chk.ok(_straight(b2.p0, b.p0, step)):
            continue
        yield a2, b2


def _connect(a: Pass, b: Pass, chk: _Checker, r: float, step: float):
    """(a', b', (N,2) curve) joining the end of pass a to the start of pass b, or None: one Dubins curve
    from the ends extended or trimmed, else two through a waypoint pose (:func:`_via_points`)."""
    for a2, b2 in _ends(a, b, chk, step):
        curve = _dubins_ok((a2.p1[0], a2.p1[1], a2.yaw), (b2.p0[0], b2.p0[1], b2.yaw), chk, r, step)
        if curve is not None:
            return a2, b2, curve
    for a2, b2 in list(_ends(a, b, chk, step))[:4]:
        q0, q1 = (a2.p1[0], a2.p1[1], a2.yaw), (b2.p0[0], b2.p0[1], b2.yaw)
        for v in _via_points(q0, q1, chk, r):
            first = _dubins_ok(q0, v, chk, r, step)
            if first is None:
                continue
            second = _dubins_ok(v, q1, chk, r, step)
            if second is not None:
                return a2, b2, np.vstack((first, second[1:]))
    return None


VIA_SPACING = 1.0
"""[m] grid of the waypoint poses tried where no single Dubins curve joins two passes"""

VIA_MAX = 400
"""waypoint poses tried per connection at most (the nearest to the two ends first)"""


def _via_points(q0, q1, chk: _Checker, r: float):
    """Candidate waypoint poses (x, y, yaw) between two pass ends: a grid over the free space within two
    turning diameters of them, eight headings each, by the length of the detour through them."""
    from shapely import points

    a, b = np.array(q0[:2]), np.array(q1[:2])
    lo, hi = np.minimum(a, b) - 4 * r, np.maximum(a, b) + 4 * r
    xs = np.arange(lo[0], hi[0] + 1e-9, VIA_SPACING)
    ys = np.arange(lo[1], hi[1] + 1e-9, VIA_SPACING)
    grid = np.array([(x, y) for x in xs for y in ys])
    if not len(grid):
        return
    free = chk.inside.covers(points(grid))
    if chk.obst is not None:
        free &= chk.obst.distance(points(grid)) >= chk.clearance + 0.2
    if chk.keep is not None:
        free &= chk.keep.distance(points(grid)) >= KEEP_OUT_CLEARANCE + 0.2
    grid = grid[free]
    detour = np.linalg.norm(grid - a, axis=1) + np.linalg.norm(grid - b, axis=1)
    for xy in grid[np.argsort(detour, kind="stable")][: VIA_MAX // 8]:
        for k in range(8):
            yield (float(xy[0]), float(xy[1]), k * math.pi / 4)


def _xy(p) -> str:
    return f"({p[0]:.1f}, {p[1]:.1f})"


def _unblocked(i: int, p: Pass, chk: _Checker, step: float) -> Pass:
    """Pass ``p``, trimmed at its ends by up to its ``slack`` if that clears them; ConfigError naming what
    blocks it and how wide the gap is otherwise."""
    for f0, f1 in ((0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (1.0, 1.0), (0.5, 0.5), (1.0, 0.5), (0.5, 1.0)):
        q = p.extended(-f0 * p.slack, -f1 * p.slack) if p.slack > 0 else p
        if chk.ok(_straight(q.p0, q.p1, step)):
            return Pass(q.p0, q.p1, q.transit, p.slack * (1.0 - max(f0, f1)))
        if p.slack <= 0:
            break
    core = p.extended(-p.slack, -p.slack)
    name, dist = chk.nearest(_straight(core.p0, core.p1, step))
    raise ConfigError(
        f"route: pass {i} from {_xy(p.p0)} to {_xy(p.p1)} is blocked: it comes {dist:.2f} m from {name}, "
        f"and needs route_clearance {chk.clearance:.2f} m (an aisle too narrow for route_offset?)"
    )


def propose_route(
    passes: list[Pass],
    obstacles,
    keep_out,
    bounds: tuple[float, float, float, float],
    radius: float,
    clearance: float,
    spacing: float,
    names=None,
) -> tuple[np.ndarray, Pose2]:
    """Closed patrol loop through ``passes`` in order: waypoints (N,2) [m, map] and the start pose.

    ``obstacles``/``keep_out`` are (M,2) polygons (``names``: the obstacles' labels in messages);
    waypoints are ``spacing`` apart at most and the last equals the first. Raises ConfigError naming the
    pass or turn and what blocks it if a pass is blocked or some connection has no collision-free path.
    """
    if not passes:
        raise ConfigError("route: no passes to connect")
    chk = _Checker(obstacles, keep_out, bounds, clearance, names)
    step = min(spacing, 0.25)
    ps = [_unblocked(i, p, chk, step) for i, p in enumerate(passes)]
    curves: list[np.ndarray | None] = [None] * len(ps)
    for i in range(len(ps)):
        j = (i + 1) % len(ps)
        res = _connect(ps[i], ps[j], chk, radius, step)
        if res is None:
            a, b = np.array(ps[i].p1), np.array(ps[j].p0)
            gap = chk.narrowest_gap(a, b, 2 * radius + clearance)
            need = 2 * (radius + clearance)
            where = (
                f"; the narrowest gap near it is {gap[0]:.2f} m, between {gap[1]} and {gap[2]}"
                if gap is not None and gap[0] < need
                else ""
            )
            raise ConfigError(
                f"route: no collision-free turn of radius {radius} m from pass {i} (ends at {_xy(a)}) to "
                f"pass {j} (starts at {_xy(b)}): a turn needs {need:.2f} m of free width{where}"
            )
        # extending pass 0 at its start (j == 0) leaves curve 0, which leaves from its end, valid
        ps[i], ps[j], curves[i] = res
    # assemble: pass 0, curve 0, pass 1, ..., pass n-1, curve n-1 (back to pass 0's start)
    pieces = []
    for i, p in enumerate(ps):
        pieces.append(_straight(p.p0, p.p1, FINE_STEP))
        pieces.append(curves[i])
    dense = drop_repeated_points(np.vstack(pieces))
    route = _resample(dense, spacing)
    start = Pose2(float(ps[0].p0[0]), float(ps[0].p0[1]), float(ps[0].yaw))
    return route, start


def _resample(xy: np.ndarray, spacing: float) -> np.ndarray:
    """Points every ``spacing`` [m] of arc length along the polyline (first and last kept)."""
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    s = np.concatenate(([0.0], np.cumsum(seg)))
    n = max(2, int(math.ceil(s[-1] / spacing)) + 1)
    t = np.linspace(0.0, s[-1], n)
    return np.column_stack((np.interp(t, s, xy[:, 0]), np.interp(t, s, xy[:, 1])))
