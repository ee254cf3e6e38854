"""A :class:`sim.world.lot.Lot` from a checked layout: structure, markings, spots with their entrances and
rows, vehicles parked as the generator parks them, and the route (planned when the file has none)."""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from perception.geometry import Pose2, box_corners, drop_repeated_points
from robot.config import ConfigError
from sim.world.layout.checks import INSIDE_TOL, fit_rectangle
from sim.world.layout.read import (
    DEFAULT_DIAMETER,
    DEFAULT_HEIGHT,
    STRUCTURE_KINDS,
    Item,
    Layout,
    read_layout,
    snap,
    snap_yaw,
)
from sim.world.lot import (
    CURB_WIDTH,
    VEHICLE_SIZES,
    Lot,
    LotConfig,
    Marking,
    Spot,
    Static,
    Vehicle,
    park_vehicle,
    vehicle_looks,
)

ROW_GAP = 10.0
"""[m] collinear spots facing the same way with a larger gap between entrances are separate rows"""


# --------------------------------------------------------------------------------------------- lot parts
def _structure_id(it: Item) -> str:
    """The MJCF id: the feature id without a leading ``<kind>-`` (the export adds it back)."""
    pre = f"{it.kind}-"
    return it.id[len(pre) :] if it.id.startswith(pre) and len(it.id) > len(pre) else it.id


def _statics(lay: Layout) -> list[Static]:
    out: list[Static] = []
    for it in lay.of(*STRUCTURE_KINDS):
        sid = _structure_id(it)
        h = float(it.props.get("height_m") or DEFAULT_HEIGHT.get(it.kind, 0.0))
        if it.kind == "curb":
            w = float(it.props.get("width_m") or CURB_WIDTH)
            n = len(it.xy) - 1
            for k in range(n):
                a, b = it.xy[k], it.xy[k + 1]
                if np.linalg.norm(b - a) < 1e-3:
                    continue
                c = (a + b) / 2
                yaw = math.atan2(b[1] - a[1], b[0] - a[0])
                size = (float(np.linalg.norm(b - a)), w)
                out.append(
                    Static(
                        sid if n == 1 else f"{sid}/{k}",
                        "curb",
                        "box",
                        c,
                        yaw,
                        size,
                        h,
                        box_corners(c, yaw, *size),
                    )
                )
        elif it.kind in ("pole", "tree"):
            d = float(it.props.get("diameter_m") or DEFAULT_DIAMETER[it.kind])
            c = it.xy[0]
            ang = np.arange(8) * (2 * math.pi / 8)
            fp = np.column_stack((c[0] + d / 2 * np.cos(ang), c[1] + d / 2 * np.sin(ang)))
            out.append(Static(sid, it.kind, "cylinder", c, 0.0, (d, d), h, fp))
        else:
            c, yaw, length, width = fit_rectangle(it)
            out.append(
                Static(sid, it.kind, "box", c, yaw, (length, width), h, box_corners(c, yaw, length, width))
            )
    names = [f"{s.kind}/{s.id}" for s in out]
    dup = next((n for n in names if names.count(n) > 1), None)
    if dup is not None:
        raise ConfigError(f"{lay.source}: two structures are both named static/{dup}")
    return out


def _markings(lay: Layout) -> list[Marking]:
    out = []
    for it in lay.of("marking"):
        w, col = float(it.props["width_m"]), str(it.props["color"])
        n = len(it.xy) - 1
        for k in range(n):
            out.append(Marking(it.id if n == 1 else f"{it.id}.{k}", it.xy[k], it.xy[k + 1], w, col))
    return out


ENTRANCE_REACH = 3.0
"""[m] how far beyond a spot's side the importer looks for the aisle it opens onto"""


ENTRANCE_MIN_FREE = 1.2
"""[m] free paved depth beyond a side that makes it open (a car drives in over it)"""


AISLE_REACH = 15.0
"""[m] how far the free depths of two open sides are compared when nothing else tells them apart"""


@dataclass(frozen=True)
class _Side:
    """One candidate entrance of a spot: edge index, outward unit normal, free depth [m] beyond it and
    what ends that depth (a feature's label, or "nothing")."""

    edge: int
    normal: np.ndarray
    free: float
    stop: str


class _Surroundings:
    """What may close a spot's side: other spots, structure footprints (curbs with their width), paint
    along the side, and the outside of the ``lot`` polygon."""

    def __init__(self, lay: Layout, statics: list[Static]) -> None:
        from shapely.geometry import LineString, Polygon
        from shapely.strtree import STRtree

        spots = lay.of("spot")
        self.geoms = [Polygon(it.xy) for it in spots] + [Polygon(s.footprint) for s in statics]
        self.names = [f"spot {it.id!r}" for it in spots] + [f"{s.kind} {s.id!r}" for s in statics]
        self.tree = STRtree(self.geoms)
        marks = lay.of("marking")
        self.paint = [LineString(it.xy) for it in marks]
        self.paint_names = [f"marking {it.id!r}" for it in marks]
        self.paint_tree = STRtree(self.paint) if self.paint else None
        lots = lay.of("lot")
        self.area = Polygon(lots[0].xy).buffer(INSIDE_TOL) if lots else None

    def side(self, it: Item, k: int, i: int, reach: float) -> _Side:
        """The free depth beyond edge i of spot ``it`` (spot index ``k``): the distance from the edge's
        middle 60 % to the nearest thing a strip ``reach`` deep beyond it meets (0 for a painted line
        along the edge)."""
        from shapely.geometry import LineString, Polygon

        a, b = it.xy[i], it.xy[(i + 1) % 4]
        d = (b - a) / np.linalg.norm(b - a)
        nrm = np.array([-d[1], d[0]])
        if nrm @ ((a + b) / 2 - it.xy.mean(axis=0)) < 0:
            nrm = -nrm
        if self.paint_tree is not None:
            band = LineString([a, b]).buffer(0.3)
            for j in self.paint_tree.query(band):
                if self.paint[int(j)].intersection(band).length > 0.5 * float(np.linalg.norm(b - a)):
                    return _Side(i, nrm, 0.0, f"{self.paint_names[int(j)]} along it")  # an edge/back line
        a2, b2 = a + 0.2 * (b - a), b - 0.2 * (b - a)
        edge = LineString([a2, b2])
        strip = Polygon([a2 + 0.01 * nrm, b2 + 0.01 * nrm, b2 + reach * nrm, a2 + reach * nrm])
        free, stop = reach, "nothing"
        for j in self.tree.query(strip):
            j = int(j)
            if j == k or not self.geoms[j].intersects(strip):
                continue
            dist = float(self.geoms[j].distance(edge))
            if dist < free:
                free, stop = dist, self.names[j]
        if self.area is not None and not self.area.covers(strip):
            dist = float(strip.difference(self.area).distance(edge))
            if dist < free:
                free, stop = dist, "the edge of the lot"
        return _Side(i, nrm, free, stop)


def _adjacent(items: list[Item]) -> dict[int, list[int]]:
    """Per spot, the spots sharing most of one of its edges (neighbours in a row, or back to back)."""
    from shapely.geometry import Polygon
    from shapely.strtree import STRtree

    polys = [Polygon(it.xy) for it in items]
    tree = STRtree(polys)
    out: dict[int, list[int]] = {k: [] for k in range(len(items))}
    for k, p in enumerate(polys):
        shortest = float(np.min(np.linalg.norm(np.roll(items[k].xy, -1, axis=0) - items[k].xy, axis=1)))
        for j in tree.query(p.buffer(0.05)):
            j = int(j)
            if j > k and p.buffer(0.05).intersection(polys[j].exterior).length > 0.5 * shortest:
                out[k].append(j)
                out[j].append(k)
    return out


def _choose_entrances(lay: Layout, items: list[Item], sides: list[list[_Side]], route) -> list[int]:
    """Per spot the index of its entrance edge, among its open candidate sides (free depth at least
    ``ENTRANCE_MIN_FREE``): the only open one; else (both open) the one nearer the layout's route; else
    the one facing the way its neighbours face; else the one with the longer free run into the aisle
    (up to ``AISLE_REACH``). ConfigError naming what closes each side when no side is open, or when
    nothing tells two open sides apart."""
    from shapely.geometry import LineString, Point

    chosen: dict[int, _Side] = {}
    both: list[int] = []
    for k, (it, cand) in enumerate(zip(items, sides)):
        open_ = [c for c in cand if c.free >= ENTRANCE_MIN_FREE]
        if not open_:
            why = "; ".join(f"{c.free:.2f} m to {c.stop}" for c in cand)
            raise ConfigError(
                f"{lay.source}: {it.name}: no side opens onto an aisle ({why}); give an entrance property"
            )
        if len(open_) == 1:
            chosen[k] = open_[0]
        else:
            both.append(k)
    if route is not None and both:
        line = LineString(route)
        for k in list(both):
            it = items[k]
            dist = [line.distance(Point(*(it.xy[c.edge] + it.xy[(c.edge + 1) % 4]) / 2)) for c in sides[k]]
            if abs(dist[0] - dist[1]) > 0.5:
                chosen[k] = sides[k][int(np.argmin(dist))]
                both.remove(k)
    neighbours = _adjacent(items)
    changed = True
    while changed and both:  # a row faces one way: the neighbours' side
        changed = False
        for k in list(both):
            votes = [chosen[j].normal for j in neighbours[k] if j in chosen]
            score = [sum(float(c.normal @ v) for v in votes) for c in sides[k]]
            if votes and abs(score[0] - score[1]) > 1e-6:
                chosen[k] = sides[k][int(np.argmax(score))]
                both.remove(k)
                changed = True
    if both:
        surround = _Surroundings(lay, _statics(lay))
    for k in both:
        far = [surround.side(items[k], k, c.edge, AISLE_REACH) for c in sides[k]]
        if abs(far[0].free - far[1].free) < 1.0:
            raise ConfigError(
                f"{lay.source}: {items[k].name}: both sides open onto aisles ({far[0].free:.1f} and "
                f"{far[1].free:.1f} m free); give an entrance property or a route"
            )
        chosen[k] = sides[k][int(np.argmax([f.free for f in far]))]
    return [chosen[k].edge for k in range(len(items))]


def _spots(lay: Layout) -> list[Spot]:
    items = lay.of("spot")
    surround = _Surroundings(lay, _statics(lay))
    routes = lay.of("route")
    given: dict[int, np.ndarray] = {}
    sides: list[list[_Side]] = []
    for k, it in enumerate(items):
        xy = it.xy
        edges = np.linalg.norm(np.roll(xy, -1, axis=0) - xy, axis=1)
        pair_a = edges[0] + edges[2]
        pair_b = edges[1] + edges[3]
        short = (0, 2) if pair_a <= pair_b else (1, 3)
        long = (1, 3) if short == (0, 2) else (0, 2)
        cand = long if it.props.get("type") == "parallel" else short
        cand_sides = [surround.side(it, k, i, ENTRANCE_REACH) for i in cand]
        if it.props.get("entrance") is not None:
            e = snap(lay.proj.to_local(np.array([q[:2] for q in it.props["entrance"]], float)))
            i = _edge_of(xy, e)
            if i is None:
                raise ConfigError(f"{lay.source}: {it.name}: entrance is not one of the spot's edges")
            given[k] = e
            nrm = next((c.normal for c in cand_sides if c.edge == i), surround.side(it, k, i, 0.1).normal)
            cand_sides = [_Side(i, nrm, ENTRANCE_REACH, "given")]  # it decides, and votes for its row
        sides.append(cand_sides)
    edges = _choose_entrances(lay, items, sides, routes[0].xy if routes else None)
    raw = []
    for k, it in enumerate(items):
        i = edges[k]
        raw.append((it, i, given[k] if k in given else np.array([it.xy[i], it.xy[(i + 1) % 4]])))
    return _with_rows(raw)


def _edge_of(xy: np.ndarray, e: np.ndarray) -> int | None:
    for i in range(4):
        a, b = xy[i], xy[(i + 1) % 4]
        if (np.linalg.norm(a - e[0]) < 0.05 and np.linalg.norm(b - e[1]) < 0.05) or (
            np.linalg.norm(a - e[1]) < 0.05 and np.linalg.norm(b - e[0]) < 0.05
        ):
            return i
    return None


def _axis(it: Item, i: int) -> np.ndarray:
    xy = it.xy
    a, b = xy[i], xy[(i + 1) % 4]
    if it.props.get("type") == "parallel":
        d = (b - a) / np.linalg.norm(b - a)
        n = np.array([-d[1], d[0]])
        return n if n @ (xy.mean(axis=0) - (a + b) / 2) > 0 else -n
    v = (xy[(i + 2) % 4] - b) + (xy[(i - 1) % 4] - a)
    return v / np.linalg.norm(v)


def _with_rows(raw) -> list[Spot]:
    """Spots with row indices: a row = spots facing the same way whose entrances lie on one line without
    gaps over ``ROW_GAP`` (the route makes one pass per row)."""
    info = []
    for it, i, e in raw:
        ax = _axis(it, i)
        d = (e[1] - e[0]) / np.linalg.norm(e[1] - e[0])
        if d[0] < -1e-9 or (abs(d[0]) <= 1e-9 and d[1] < 0):
            d = -d
        info.append((it, e, ax, d))
    rows: list[list[int]] = []
    for k, (_, e, ax, d) in enumerate(info):
        for row in rows:
            _, e0, ax0, d0 = info[row[0]]
            n0 = np.array([-d0[1], d0[0]])
            if (
                ax @ ax0 > math.cos(math.radians(5))
                and abs(d @ d0) > math.cos(math.radians(5))
                and abs((e.mean(0) - e0.mean(0)) @ n0) < 0.3
            ):
                row.append(k)
                break
        else:
            rows.append([k])
    split: list[list[int]] = []
    for row in rows:
        d0 = info[row[0]][3]
        span = sorted(row, key=lambda k: float(info[k][1].mean(0) @ d0))
        cur = [span[0]]
        for k in span[1:]:
            prev_end = max(float(p @ d0) for p in info[cur[-1]][1])
            start = min(float(p @ d0) for p in info[k][1])
            if start - prev_end > ROW_GAP:
                split.append(cur)
                cur = []
            cur.append(k)
        split.append(cur)
    row_of = {k: r for r, row in enumerate(split) for k in row}
    return [
        Spot(it.id, str(it.props["type"]), it.xy, e, row_of[k], ax) for k, (it, e, ax, _) in enumerate(info)
    ]


def spot_params(p: LotConfig, spot: Spot) -> LotConfig:
    """``p`` with the stall dimensions of ``spot`` (what :func:`sim.world.lot.park_vehicle` reads)
    [m, deg]."""
    xy = spot.polygon
    i = _edge_of(xy, spot.entrance)
    i = 0 if i is None else i
    e = xy[(i + 1) % 4] - xy[i]
    le = float(np.linalg.norm(e))
    side = (
        float(np.linalg.norm(xy[(i + 2) % 4] - xy[(i + 1) % 4]) + np.linalg.norm(xy[(i - 1) % 4] - xy[i])) / 2
    )
    sin_t = min(abs(float(e[0] * spot.axis[1] - e[1] * spot.axis[0])) / le, 1.0)
    if spot.type == "parallel":
        return p.model_copy(update={"parallel_length": le, "parallel_width": side * sin_t})
    upd: dict[str, Any] = {"stall_width": le * sin_t, "stall_length": side * sin_t}
    if spot.type == "angled":
        upd.update(angle_deg=math.degrees(math.asin(sin_t)), angled_length=side)
    return p.model_copy(update=upd)


def _nearest_class(length: float, width: float) -> str:
    return min(
        VEHICLE_SIZES, key=lambda c: (VEHICLE_SIZES[c][0] - length) ** 2 + (VEHICLE_SIZES[c][1] - width) ** 2
    )


def _vehicles(
    lay: Layout, p: LotConfig, spots: list[Spot], statics: list[Static], rng: np.random.Generator
) -> list[Vehicle]:
    from shapely.geometry import Point, Polygon

    occ_rng, place_rng, look_rng = rng.spawn(3)
    given: dict[str, tuple[Item, tuple]] = {}
    free: list[tuple[Item, tuple]] = []
    spot_poly = {s.id: Polygon(s.polygon) for s in spots}
    for it in lay.of("vehicle"):
        fit = fit_rectangle(it)
        sid = it.props.get("spot_id")
        if sid is None:
            sid = next((s.id for s in spots if spot_poly[s.id].contains(Point(fit[0]))), None)
        if sid is None:
            free.append((it, fit))
        elif str(sid) in given:
            raise ConfigError(
                f"{lay.source}: {it.name}: spot {sid!r} already holds vehicle {given[str(sid)][0].id!r}"
            )
        else:
            given[str(sid)] = (it, fit)
    if p.occupied is not None:
        unknown = [s for s in p.occupied if s not in spot_poly]
        if unknown:
            raise ConfigError(
                f"{lay.source}: lot.occupied names spots {unknown[:3]} that the layout does not have"
            )
    spot_item = {it.id: it for it in lay.of("spot")}
    avoid = [Polygon(s.footprint) for s in statics]
    avoid += [Polygon(box_corners(f[0], f[1], f[2], f[3])) for _, f in list(given.values()) + free]
    plates = ("front", "back") if p.plates == "both" else (p.plates,)
    placed: list[tuple[str | None, Item | None, str, np.ndarray, float, float, float, float]] = []
    for s in spots:
        u = float(occ_rng.random())  # one draw per spot, whatever decides
        flag = spot_item[s.id].props.get("occupied")
        if s.id in given:
            if flag is False:
                raise ConfigError(
                    f"{lay.source}: {spot_item[s.id].name}: occupied is false "
                    f"but vehicle {given[s.id][0].id!r} is in it"
                )
            it, (c, yaw, vl, vw) = given[s.id]
            cls = it.props.get("size_class") or _nearest_class(vl, vw)
            placed.append(
                (s.id, it, cls, c, yaw, vl, vw, float(it.props.get("height_m") or VEHICLE_SIZES[cls][2]))
            )
            continue
        occupied = (
            flag if flag is not None else (s.id in p.occupied if p.occupied is not None else u < p.occupancy)
        )
        if not occupied:
            continue
        try:
            cls, c, yaw, poly = park_vehicle(spot_params(p, s), s, avoid, place_rng)
        except ConfigError as err:
            raise ConfigError(
                f"{lay.source}: {spot_item[s.id].name}: {str(err).removeprefix('lot: ')}"
            ) from None
        avoid.append(poly)
        vl, vw, vh, _ = VEHICLE_SIZES[cls]
        placed.append((s.id, None, cls, snap(c), snap_yaw(yaw), float(snap(vl)), float(snap(vw)), vh))
    for it, (c, yaw, vl, vw) in free:
        cls = it.props.get("size_class") or _nearest_class(vl, vw)
        placed.append(
            (None, it, cls, c, yaw, vl, vw, float(it.props.get("height_m") or VEHICLE_SIZES[cls][2]))
        )
    used = {str(it.props.get("vehicle_id", it.id)) for _, it, *_ in placed if it is not None}
    out: list[Vehicle] = []
    n = 0
    for sid, it, cls, c, yaw, vl, vw, vh in placed:
        colour, plate = vehicle_looks(look_rng)  # always drawn: file and parked vehicles draw alike
        if it is not None:
            vid = str(it.props.get("vehicle_id", it.id))
            colour = tuple(float(v) for v in it.props["rgb"]) if it.props.get("rgb") is not None else colour
            plate = str(it.props.get("plate", plate))
        else:
            n += 1
            while f"V{n:03d}" in used:
                n += 1
            vid = f"V{n:03d}"
        out.append(
            Vehicle(vid, sid, np.asarray(c, float), float(yaw), vl, vw, vh, cls, plate, colour, plates)
        )
    return out


def _bounds(lay: Layout, p: LotConfig) -> tuple[float, float, float, float]:
    lots = lay.of("lot")
    if lots:
        xy = lots[0].xy
        return tuple(float(v) for v in (xy[:, 0].min(), xy[:, 1].min(), xy[:, 0].max(), xy[:, 1].max()))
    pts = [it.xy for it in lay.of("marking", "spot", "vehicle", "curb", "island", "route")]
    if not pts:
        raise ConfigError(f"{lay.source}: the layout has no spots, markings or lot polygon")
    a = np.vstack(pts)
    m = p.aisle_width
    lo, hi = snap(a.min(axis=0) - m), snap(a.max(axis=0) + m)
    return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


# --------------------------------------------------------------------------------------------- route
def _densify(xy: np.ndarray, spacing: float) -> np.ndarray:
    """Insert points on segments longer than ``spacing`` [m]; existing vertices stay (a fixed point)."""
    out = [xy[0]]
    for a, b in itertools.pairwise(xy):
        n = int(math.ceil(np.linalg.norm(b - a) / spacing - 0.01))
        for k in range(1, n):
            out.append(a + (b - a) * (k / n))
        out.append(b)
    return np.array(out)


def _canonical_route(xy: np.ndarray, spacing: float) -> tuple[np.ndarray, Pose2]:
    wp = drop_repeated_points(snap(_densify(snap(xy), spacing)))
    if len(wp) < 2:
        raise ConfigError("route: needs at least 2 distinct waypoints")
    d = wp[1] - wp[0]
    return wp, Pose2(float(wp[0, 0]), float(wp[0, 1]), math.atan2(d[1], d[0]))


def _route(
    lay: Layout, p: LotConfig, spots: list[Spot], vehicles: list[Vehicle], statics: list[Static], bounds
):
    from shapely.geometry import LineString, Polygon

    from sim.world.route import Pass, propose_route, row_passes

    given = lay.of("route")
    if given:
        it = given[0]
        xy = it.xy
        if np.linalg.norm(xy[-1] - xy[0]) > 1e-3:
            xy = np.vstack([xy, xy[:1]])
        line = LineString(xy)
        for s in statics:
            if line.intersects(Polygon(s.footprint)):
                raise ConfigError(f"{lay.source}: {it.name}: route crosses {s.kind} {s.id!r}")
        for v in vehicles:
            if line.intersects(Polygon(v.footprint())):
                raise ConfigError(
                    f"{lay.source}: {it.name}: route crosses vehicle {v.id!r} (in spot {v.spot_id})"
                )
        return _canonical_route(xy, p.route_spacing)
    if not spots:
        raise ConfigError(
            f"{lay.source}: no spots to plan a patrol route along; add a route LineString to the layout"
        )
    passes = row_passes(spots, p.route_offset, lead=1.0)
    kwargs = dict(
        obstacles=[v.footprint() for v in vehicles] + [s.footprint for s in statics],
        keep_out=[s.polygon for s in spots],
        bounds=bounds,
        radius=p.route_turn_radius,
        clearance=p.route_clearance,
        spacing=p.route_spacing,
        names=[f"vehicle {v.id!r}" for v in vehicles] + [f"{s.kind} {s.id!r}" for s in statics],
    )
    candidates = [passes] if len(passes) % 2 == 0 else []
    # an odd pass count (or a failed even one) drives back along a lane beside an outer pass
    for base in dict.fromkeys([passes[-1], passes[0]]):
        yaw = base.yaw + math.pi
        n = np.array([-math.sin(yaw), math.cos(yaw)])
        for shift in (2.5, -2.5, 1.5, -1.5, 0.0):
            a = (base.p1[0] + shift * n[0], base.p1[1] + shift * n[1])
            b = (base.p0[0] + shift * n[0], base.p0[1] + shift * n[1])
            candidates.append(passes + [Pass(a, b, transit=True)])
    last: ConfigError | None = None
    for cand in candidates:
        try:
            route, _ = propose_route(cand, **kwargs)
            return _canonical_route(route, p.route_spacing)
        except ConfigError as err:
            last = err
    raise ConfigError(f"{lay.source}: no patrol route found ({last}); add a route LineString to the layout")


# --------------------------------------------------------------------------------------------- entry
def lot_from_layout(lay: Layout, params: LotConfig, rng: np.random.Generator) -> Lot:
    """The Lot of a checked layout; randomness (occupancy, parking, looks) from ``rng``."""
    statics = _statics(lay)
    markings = _markings(lay)
    spots = _spots(lay)
    vehicles = _vehicles(lay, params, spots, statics, rng)
    bounds = _bounds(lay, params)
    route, start = _route(lay, params, spots, vehicles, statics, bounds)
    return Lot(params, tuple(markings), tuple(spots), tuple(vehicles), tuple(statics), bounds, route, start)


def lot_from_geojson(source, params: LotConfig, rng: np.random.Generator) -> Lot:
    """Read, check and build the lot of a layout (path, JSON text or dict) in the map frame of its origin."""
    return lot_from_layout(read_layout(source), params, rng)
