"""Patrol route proposal: pass every spot entrance, along the aisles, with turns an Ackermann robot makes.

A route is a sequence of straight *passes* (one per row: the row's entrance line moved ``offset`` into
the aisle, so a forward-down camera sees each stall from ~``offset`` metres; plus transit passes the
caller adds) joined by Dubins curves of radius ``radius`` (forward driving only, curvature ≤ 1/radius),
closed back to the start. Every connection is the shortest Dubins word whose samples keep
``clearance`` from obstacles (vehicles, structure) and from the paved edge, and 0.5 m from stall
polygons (the robot stays in the aisles); pass ends may be extended or (transit passes) trimmed to make
a connection feasible.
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
    """A straight drive p0 → p1 [m, map]; ``transit`` passes may be shortened at either end."""

    p0: tuple[float, float]
    p1: tuple[float, float]
    transit: bool = False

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
    return [Pass(a, b) if k % 2 == 0 else Pass(b, a) for k, (_, a, b) in enumerate(lanes)]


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
    def __init__(self, obstacles, keep_out, bounds, clearance: float):
        from shapely.geometry import Polygon, box
        from shapely.ops import unary_union

        self.obst = unary_union([Polygon(o) for o in obstacles]) if obstacles else None
        self.keep = unary_union([Polygon(k) for k in keep_out]) if keep_out else None
        x0, y0, x1, y1 = bounds
        self.inside = box(x0 + clearance, y0 + clearance, x1 - clearance, y1 - clearance)
        self.clearance = clearance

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


def _connect(a: Pass, b: Pass, chk: _Checker, r: float, step: float):
    """(a', b', (N,2) curve) joining the end of pass a to the start of pass b, or None."""
    ext_a = _EXT_TRANSIT if a.transit else _EXT_ROW
    ext_b = _EXT_TRANSIT if b.transit else _EXT_ROW
    combos = sorted(((ea, eb) for ea in ext_a for eb in ext_b), key=lambda e: (abs(e[0]) + abs(e[1]), e))
    for ea, eb in combos:
        if (a.transit and a.length + ea < 1.0) or (b.transit and b.length + eb < 1.0):
            continue
        a2, b2 = a.extended(0.0, ea), b.extended(eb, 0.0)
        if not (chk.ok(_straight(a.p1, a2.p1, step)) and chk.ok(_straight(b2.p0, b.p0, step))):
            continue
        q0 = (a2.p1[0], a2.p1[1], a2.yaw)
        q1 = (b2.p0[0], b2.p0[1], b2.yaw)
        for word, lengths in dubins_words(q0, q1, r):
            pts = sample_dubins(q0, word, lengths, r, step)
            if chk.ok(pts[:, :2]):
                return a2, b2, sample_dubins(q0, word, lengths, r, FINE_STEP)[:, :2]
    return None


def propose_route(
    passes: list[Pass],
    obstacles,
    keep_out,
    bounds: tuple[float, float, float, float],
    radius: float,
    clearance: float,
    spacing: float,
) -> tuple[np.ndarray, Pose2]:
    """Closed patrol loop through ``passes`` in order: waypoints (N,2) [m, map] and the start pose.

    ``obstacles``/``keep_out`` are (M,2) polygons; waypoints are ``spacing`` apart at most and the last
    equals the first. Raises ConfigError if some connection has no collision-free Dubins curve.
    """
    if not passes:
        raise ConfigError("route: no passes to connect")
    chk = _Checker(obstacles, keep_out, bounds, clearance)
    step = min(spacing, 0.25)
    ps = list(passes)
    for i, p in enumerate(ps):
        if not chk.ok(_straight(p.p0, p.p1, step)):
            raise ConfigError(
                f"route: pass {i} from {p.p0} to {p.p1} is blocked (aisle too narrow for route_offset?)"
            )
    curves: list[np.ndarray | None] = [None] * len(ps)
    for i in range(len(ps)):
        j = (i + 1) % len(ps)
        res = _connect(ps[i], ps[j], chk, radius, step)
        if res is None:
            raise ConfigError(
                f"route: no collision-free turn of radius {radius} m from pass {i} to pass {j} "
                "(aisles or end_aisle_width too narrow?)"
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
