"""Procedural parking lots: ``generate_lot(params, rng) -> Lot``, pure and deterministic.

Layout (map frame: x east, y north, origin at the south-west corner of the paved area)::

    y ▲   ┌──────────── curb ─────────────┐
      │   │  aisle n                       │      rows run along x; a *band* is two rows back to
      │   │ [isl][ row 2b+1 ▼ entrance ][isl]     back (row 2b faces the aisle below it, row 2b+1
      │   │ [isl][ row 2b   ▲ entrance ][isl]     the aisle above); an odd last row is a single band
      │   │  aisle 0                       │      backed by the north curb. Cross aisles of width
      └── └────────────────────────────────┘ ─►x  ``end_aisle_width`` join the aisles at both ends.

Stall geometry per type (``w`` = stall width, ``L`` = stall length, θ = angle to the aisle):

* ``perpendicular``: w × L rectangles; separators of length L perpendicular to the aisle.
* ``angled``: parallelograms; separators of length ``angled_length`` (La) at θ to the entrance line,
  w apart measured perpendicular to the separators (so the pitch along the aisle is w / sin θ and the
  depth La sin θ); separators lean towards +x from the entrance to the back. La defaults to 6.5 m so
  that a sedan's rectangle fits the parallelogram (needs length + width / tan θ).
* ``parallel``: ``parallel_length`` along the aisle × ``parallel_width`` deep.
* ``cluster2x2``: perpendicular stalls in pairs separated by ``cluster_gap``; two cluster rows back to
  back make the 2 × 2 clusters.

Spot polygons run along the separators' centre lines (with double lines: the centre between the pair).
With ``end_lines`` false the outermost separator of each row is not painted; ``back_lines`` paints one
line along the back of each band. Double lines straddle the nominal separator ``double_line_gap`` apart
(the row's two end separators stay single).

Vehicles: sizes compact … pickup, centred laterally with noise, ``back_gap`` from the back line, a
heading noise, some shifted over a line (at most ``MAX_PROTRUSION`` out of the entrance); placements
that would come within 5 cm of another vehicle or a curb/island/pole are redrawn with less noise, then
tried at fixed lateral shifts, then with the narrowest allowed class. Vehicles carry a licence plate text
(geoms in ``sim.world.mjcf``).

IDs: rows are lettered A, B, …; spot ``B07`` is the 7th stall of row B from the west; markings
``B-sep07`` (separator between B06 and B07; ``B-sep07b`` the second line of a double pair),
``AB-back`` (band back line), vehicles ``V001`` …, statics ``<kind>``-local integers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from perception.geometry import Pose2, box_corners, ccw
from robot.config import ConfigError, Strict

SpotType = Literal["perpendicular", "angled", "parallel", "cluster2x2"]
Layout = Literal["perpendicular", "angled", "parallel", "cluster2x2", "mixed", "random"]
LineColour = Literal["white", "yellow"]
VehicleClass = Literal["compact", "sedan", "suv", "van", "pickup"]

MIXED_CYCLE: tuple[str, ...] = (
    "perpendicular",
    "perpendicular",
    "angled",
    "angled",
    "cluster2x2",
    "cluster2x2",
    "parallel",
)
"""Row types of a ``mixed`` lot when ``row_types`` is not given (repeated as needed)."""

VEHICLE_SIZES: dict[str, tuple[float, float, float, float]] = {
    # class: length [m], width [m], height [m], relative frequency
    "compact": (3.95, 1.72, 1.45, 0.25),
    "sedan": (4.70, 1.82, 1.45, 0.30),
    "suv": (4.75, 1.92, 1.75, 0.25),
    "van": (5.10, 1.98, 1.95, 0.10),
    "pickup": (5.60, 2.02, 1.90, 0.10),
}

VEHICLE_COLOURS: tuple[tuple[float, float, float], ...] = (
    (0.85, 0.85, 0.86),
    (0.12, 0.12, 0.13),
    (0.55, 0.56, 0.58),
    (0.62, 0.08, 0.08),
    (0.10, 0.20, 0.45),
    (0.80, 0.78, 0.70),
    (0.25, 0.30, 0.25),
    (0.40, 0.40, 0.42),
    (0.92, 0.92, 0.90),
    (0.30, 0.15, 0.10),
)

CURB_WIDTH = 0.2
CURB_HEIGHT = 0.15
ISLAND_HEIGHT = 0.15
EDGE_MARGIN = 0.3
"""[m] paved strip behind a single row backed by the north curb."""


# --------------------------------------------------------------------------------------------- params
class LotConfig(Strict):
    """Lot generator parameters [m, deg]. Defaults: a small two-row perpendicular lot."""

    layout: Layout = "perpendicular"
    row_types: tuple[SpotType, ...] | None = Field(
        None, description="mixed only: type per row, south to north"
    )
    rows: int = Field(2, ge=0, le=20)
    spots_per_row: int = Field(
        8, ge=0, le=200, description="per row; mixed: perpendicular stalls' worth of length"
    )
    row_spots: tuple[int, ...] | None = Field(
        None, description="stalls per row, south to north (repeated as needed; 2×2 cluster rows: even)"
    )
    stall_width: float = Field(2.7, gt=0.0, le=50.0)
    stall_length: float = Field(5.5, gt=0.0, le=50.0)
    angle_deg: float = Field(60.0, ge=30.0, le=80.0, description="[deg] angled stalls, separator to aisle")
    angled_length: float = Field(6.5, gt=0.0, le=50.0, description="[m] angled stalls, along the separator")
    parallel_width: float = Field(2.5, gt=0.0, le=50.0)
    parallel_length: float = Field(6.7, gt=0.0, le=50.0)
    cluster_gap: float = Field(1.2, ge=0.0, le=20.0, description="[m] between 2-stall clusters")
    line_width: float = Field(0.12, ge=0.03, le=0.4)
    line_color: LineColour = "white"
    row_colors: tuple[LineColour, ...] | None = Field(
        None,
        description="paint colour per row, south to north (repeated; a band's back line: its first row's)",
    )
    double_lines: bool = False
    double_line_gap: float = Field(0.35, gt=0.0, le=1.0, description="[m] centre to centre of a double pair")
    end_lines: bool = True
    back_lines: bool = True
    aisle_width: float = Field(6.5, ge=3.0, le=30.0)
    end_aisle_width: float = Field(8.0, ge=3.0, le=40.0, description="[m] cross aisles at both row ends")
    length: float | None = Field(None, gt=0.0, description="[m] paved x extent; None = fit the rows")
    width: float | None = Field(None, gt=0.0, description="[m] paved y extent; None = fit the rows")
    # vehicles
    occupancy: float = Field(0.7, ge=0.0, le=1.0)
    occupied: tuple[str, ...] | None = Field(
        None, description="explicit occupied spot ids (overrides occupancy)"
    )
    vehicle_classes: tuple[VehicleClass, ...] = ("compact", "sedan", "suv", "van", "pickup")
    position_noise: float = Field(0.12, ge=0.0, le=1.0, description="[m] 1σ lateral")
    heading_noise_deg: float = Field(2.0, ge=0.0, le=15.0, description="[deg] 1σ")
    over_line_prob: float = Field(0.1, ge=0.0, le=1.0, description="share of vehicles crossing a line")
    back_gap: tuple[float, float] = Field((0.1, 0.4), description="[m] range of the gap to the back line")
    plates: Literal["front", "back", "both"] = "both"
    # structure
    curbs: bool = True
    islands: bool = True
    island_width: float = Field(1.2, gt=0.2, le=10.0)
    lamp_posts: bool = True
    buildings: int = Field(2, ge=0, le=8)
    fences: bool = True
    trees: bool = False
    # patrol route (sim.world.route)
    route_offset: float = Field(2.0, ge=1.0, le=4.0, description="[m] lane from a row's entrance line")
    route_turn_radius: float = Field(2.5, ge=1.3, le=20.0, description="[m] min turning radius of the route")
    route_clearance: float = Field(0.7, ge=0.3, le=3.0, description="[m] route to vehicles/structure")
    route_spacing: float = Field(0.5, gt=0.05, le=5.0, description="[m] waypoint spacing")

    @model_validator(mode="after")
    def _feasible(self) -> LotConfig:
        if self.layout == "random":
            if self.row_types is not None or self.occupied is not None:
                raise ValueError("layout 'random' draws its own rows: leave row_types and occupied unset")
            return self  # the drawn parameters are checked when they are drawn
        plan = _plan(self)  # raises ValueError with the reason
        if self.occupied is not None:
            ids = {sid for r in plan.rows for sid in r.spot_ids}
            unknown = [s for s in self.occupied if s not in ids]
            if unknown:
                raise ValueError(
                    f"occupied: unknown spot id(s) {unknown[:3]} (lot has {min(ids)}..{max(ids)})"
                )
        return self


# --------------------------------------------------------------------------------------------- results
@dataclass(frozen=True, eq=False)
class Marking:
    """A painted line: centre line p0 → p1 [m, map], width [m], colour name."""

    id: str
    p0: np.ndarray
    p1: np.ndarray
    width: float
    color: str

    @property
    def length(self) -> float:
        return float(np.linalg.norm(self.p1 - self.p0))


@dataclass(frozen=True, eq=False)
class Spot:
    """A stall: polygon (4,2) CCW [m, map]; entrance (2,2) the open side towards the aisle."""

    id: str
    type: str
    polygon: np.ndarray
    entrance: np.ndarray
    row: int
    axis: np.ndarray
    """unit vector from the entrance into the stall, along the separators (parallel: towards the curb)"""

    @property
    def center(self) -> np.ndarray:
        return self.polygon.mean(axis=0)


@dataclass(frozen=True, eq=False)
class Vehicle:
    """A parked vehicle: oriented box centre (2,) [m], yaw [rad], size [m]; plate text; rgb colour."""

    id: str
    spot_id: str | None
    center: np.ndarray
    yaw: float
    length: float
    width: float
    height: float
    size_class: str
    plate: str
    color: tuple[float, float, float]
    plates: tuple[str, ...]

    def footprint(self) -> np.ndarray:
        """(4,2) corners CCW [m, map]."""
        return box_corners(self.center, self.yaw, self.length, self.width)


@dataclass(frozen=True, eq=False)
class Static:
    """Structure: ``shape`` box (size = full length, width) or cylinder (size = diameter, diameter)."""

    id: str
    kind: str
    shape: str
    center: np.ndarray
    yaw: float
    size: tuple[float, float]
    height: float
    footprint: np.ndarray


@dataclass(frozen=True, eq=False)
class Lot:
    """A generated lot. ``bounds`` = paved area (xmin, ymin, xmax, ymax) [m]; ``route`` (N,2) closed loop."""

    params: LotConfig
    markings: tuple[Marking, ...]
    spots: tuple[Spot, ...]
    vehicles: tuple[Vehicle, ...]
    statics: tuple[Static, ...]
    bounds: tuple[float, float, float, float]
    route: np.ndarray
    start: Pose2

    def extent(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) [m] of everything including structure outside the paved area."""
        pts = [np.array([[self.bounds[0], self.bounds[1]], [self.bounds[2], self.bounds[3]]])]
        pts += [s.footprint for s in self.statics]
        a = np.vstack(pts)
        return float(a[:, 0].min()), float(a[:, 1].min()), float(a[:, 0].max()), float(a[:, 1].max())


# --------------------------------------------------------------------------------------------- plan
@dataclass(frozen=True)
class _Row:
    index: int
    type: str
    n: int
    y_entrance: float
    y_back: float
    x0: float
    extent: float  # x length of the row's paint [m]
    spot_ids: tuple[str, ...]

    @property
    def dir(self) -> float:
        """+1 if the stall opens to the south (back to the north), −1 otherwise."""
        return 1.0 if self.y_back > self.y_entrance else -1.0


@dataclass(frozen=True)
class _Plan:
    rows: tuple[_Row, ...]
    bands: tuple[tuple[int, ...], ...]  # row indices per band
    length: float
    width: float
    aisles: tuple[tuple[float, float], ...]  # (y0, y1) of each aisle


def _row_types(p: LotConfig) -> list[str]:
    if p.layout != "mixed":
        return [p.layout] * p.rows
    cycle = p.row_types or MIXED_CYCLE
    return [cycle[i % len(cycle)] for i in range(p.rows)]


def _depth(p: LotConfig, t: str) -> float:
    if t == "angled":
        return p.angled_length * math.sin(math.radians(p.angle_deg))
    if t == "parallel":
        return p.parallel_width
    return p.stall_length


def _pitch(p: LotConfig, t: str) -> float:
    """Mean x length per stall along the row [m]."""
    if t == "angled":
        return p.stall_width / math.sin(math.radians(p.angle_deg))
    if t == "parallel":
        return p.parallel_length
    if t == "cluster2x2":
        return p.stall_width + p.cluster_gap / 2
    return p.stall_width


def _count(p: LotConfig, t: str, row: int) -> int:
    if p.row_spots:
        n = p.row_spots[row % len(p.row_spots)]
        return max(n - n % 2, 2) if t == "cluster2x2" else n
    if p.layout != "mixed":
        return p.spots_per_row
    n = int(math.floor(p.spots_per_row * p.stall_width / _pitch(p, t) + 1e-9))
    if t == "cluster2x2":
        n -= n % 2
    return max(n, 1) if p.spots_per_row > 0 else 0


def _colour(p: LotConfig, row: int) -> str:
    return p.row_colors[row % len(p.row_colors)] if p.row_colors else p.line_color


def _extent(p: LotConfig, t: str, n: int) -> float:
    w = p.stall_width
    if t == "angled":
        return n * _pitch(p, t) + p.angled_length * math.cos(math.radians(p.angle_deg))
    if t == "parallel":
        return n * p.parallel_length
    if t == "cluster2x2":
        return n * w + ((n - 1) // 2) * p.cluster_gap
    return n * w


def _plan(p: LotConfig) -> _Plan:
    """Row placement; raises ValueError if the lot is impossible."""
    if p.layout == "random":
        raise ValueError("layout 'random': draw the lot's parameters first (sample_lot_params)")
    if p.rows == 0 or p.spots_per_row == 0 or (p.row_spots is not None and 0 in p.row_spots):
        raise ValueError(f"lot has zero spots (rows={p.rows}, spots_per_row={p.spots_per_row})")
    if p.row_types is not None and p.layout != "mixed":
        raise ValueError(f"row_types is only for layout 'mixed' (layout is '{p.layout}')")
    types = _row_types(p)
    island = p.island_width if p.islands else 0.0
    x0 = p.end_aisle_width + island
    rows: list[_Row] = []
    bands: list[tuple[int, ...]] = []
    aisles: list[tuple[float, float]] = [(0.0, p.aisle_width)]
    y = p.aisle_width
    i = 0
    while i < p.rows:
        pair = i + 1 < p.rows
        t0 = types[i]
        d0 = _depth(p, t0)
        n0 = _count(p, t0, i)
        rows.append(_Row(i, t0, n0, y, y + d0, x0, _extent(p, t0, n0), _ids(i, n0)))
        if pair:
            t1 = types[i + 1]
            d1 = _depth(p, t1)
            n1 = _count(p, t1, i + 1)
            rows.append(_Row(i + 1, t1, n1, y + d0 + d1, y + d0, x0, _extent(p, t1, n1), _ids(i + 1, n1)))
            bands.append((i, i + 1))
            y += d0 + d1
            aisles.append((y, y + p.aisle_width))
            y += p.aisle_width
        else:
            bands.append((i,))
            y += d0 + EDGE_MARGIN
        i += 2
    need_len = x0 + max(r.extent for r in rows) + island + p.end_aisle_width
    need_wid = y
    if p.stall_width > (p.length or math.inf) or p.stall_length > (p.width or math.inf):
        raise ValueError(
            f"stall {p.stall_width} x {p.stall_length} m is larger than the lot {p.length} x {p.width} m"
        )
    if p.length is not None and need_len > p.length + 1e-9:
        raise ValueError(f"rows need a lot {need_len:.2f} m long but length is {p.length} m")
    if p.width is not None and need_wid > p.width + 1e-9:
        raise ValueError(f"rows need a lot {need_wid:.2f} m wide but width is {p.width} m")
    length = max(need_len, p.length or 0.0)
    width = max(need_wid, p.width or 0.0)
    return _Plan(tuple(rows), tuple(bands), length, width, tuple(aisles))


def _ids(row: int, n: int) -> tuple[str, ...]:
    return tuple(f"{_letter(row)}{k + 1:02d}" for k in range(n))


def _letter(row: int) -> str:
    return chr(ord("A") + row)


# --------------------------------------------------------------------------------------------- spots
def _row_spots(p: LotConfig, r: _Row) -> list[Spot]:
    """Spot polygons of one row; columns west to east."""
    out = []
    w = p.stall_width
    ye, yb = r.y_entrance, r.y_back
    for k, sid in enumerate(r.spot_ids):
        if r.type == "angled":
            th = math.radians(p.angle_deg)
            pitch = w / math.sin(th)
            xa = r.x0 + k * pitch
            dx = p.angled_length * math.cos(th)
            e = np.array([[xa, ye], [xa + pitch, ye]])
            b = e + [dx, yb - ye]
            axis = np.array([math.cos(th), r.dir * math.sin(th)])
        else:
            if r.type == "parallel":
                xa, xb = r.x0 + k * p.parallel_length, r.x0 + (k + 1) * p.parallel_length
            elif r.type == "cluster2x2":
                xa = r.x0 + k * w + (k // 2) * p.cluster_gap
                xb = xa + w
            else:
                xa, xb = r.x0 + k * w, r.x0 + (k + 1) * w
            e = np.array([[xa, ye], [xb, ye]])
            b = e + [0.0, yb - ye]
            axis = np.array([0.0, r.dir])
        poly = ccw(np.array([e[0], e[1], b[1], b[0]]))
        out.append(Spot(sid, r.type, poly, e, r.index, axis))
    return out


# --------------------------------------------------------------------------------------------- markings
def _row_markings(p: LotConfig, r: _Row) -> list[Marking]:
    """Separator lines of one row (the band back line is added per band)."""
    lw, col = p.line_width, _colour(p, r.index)
    ye, yb = r.y_entrance, r.y_back
    lines: list[tuple[int, np.ndarray, np.ndarray]] = []  # (separator index, p0, p1)
    w = p.stall_width
    if r.type == "cluster2x2":
        for k in range(r.n + 1):
            # separator k is west of column k; cluster boundaries give two lines (east of k-1, west of k)
            if k % 2 == 0 and 0 < k < r.n:
                xe = r.x0 + k * w + (k // 2 - 1) * p.cluster_gap
                lines.append((k, np.array([xe, ye]), np.array([xe, yb])))  # east edge of the previous cluster
                xw = xe + p.cluster_gap
                lines.append((-k, np.array([xw, ye]), np.array([xw, yb])))
            else:
                x = r.x0 + k * w + (max(k - 1, 0) // 2) * p.cluster_gap
                lines.append((k, np.array([x, ye]), np.array([x, yb])))
    else:
        for k in range(r.n + 1):
            if r.type == "angled":
                th = math.radians(p.angle_deg)
                xa = r.x0 + k * w / math.sin(th)
                lines.append((k, np.array([xa, ye]), np.array([xa + p.angled_length * math.cos(th), yb])))
            else:
                pitch = p.parallel_length if r.type == "parallel" else w
                x = r.x0 + k * pitch
                lines.append((k, np.array([x, ye]), np.array([x, yb])))
    letter = _letter(r.index)
    out = []
    for k, a, b in lines:
        end = k in (0, r.n)
        if end and not p.end_lines:
            continue
        name = f"{letter}-sep{k:02d}" if k >= 0 else f"{letter}-sep{-k:02d}w"
        if p.double_lines and not end and r.type != "cluster2x2":
            d = (b - a) / np.linalg.norm(b - a)
            nrm = np.array([-d[1], d[0]]) * (p.double_line_gap / 2)
            out.append(Marking(name, a - nrm, b - nrm, lw, col))
            out.append(Marking(name + "b", a + nrm, b + nrm, lw, col))
        else:
            out.append(Marking(name, a, b, lw, col))
    return out


def _back_lines(p: LotConfig, plan: _Plan) -> list[Marking]:
    if not p.back_lines:
        return []
    out = []
    for band in plan.bands:
        rows = [plan.rows[i] for i in band]
        y = rows[0].y_back
        x1 = max(r.x0 + r.extent for r in rows)
        name = "".join(_letter(i) for i in band) + "-back"
        out.append(
            Marking(name, np.array([rows[0].x0, y]), np.array([x1, y]), p.line_width, _colour(p, band[0]))
        )
    return out


# --------------------------------------------------------------------------------------------- statics
def _box(kind: str, idx: int, x0: float, y0: float, x1: float, y1: float, h: float) -> Static:
    c = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
    size = (x1 - x0, y1 - y0)
    return Static(f"{idx}", kind, "box", c, 0.0, size, h, box_corners(c, 0.0, *size))


def _cyl(kind: str, idx: int, x: float, y: float, r: float, h: float) -> Static:
    ang = np.arange(8) * (2 * math.pi / 8)
    fp = np.column_stack((x + r * np.cos(ang), y + r * np.sin(ang)))
    return Static(f"{idx}", kind, "cylinder", np.array([x, y]), 0.0, (2 * r, 2 * r), h, fp)


def _statics(p: LotConfig, plan: _Plan, rng: np.random.Generator) -> list[Static]:
    out: list[Static] = []
    Lx, Ly = plan.length, plan.width
    cw = CURB_WIDTH
    if p.curbs:
        out += [
            _box("curb", 0, -cw, -cw, Lx + cw, 0.0, CURB_HEIGHT),
            _box("curb", 1, Lx, 0.0, Lx + cw, Ly, CURB_HEIGHT),
            _box("curb", 2, -cw, Ly, Lx + cw, Ly + cw, CURB_HEIGHT),
            _box("curb", 3, -cw, 0.0, 0.0, Ly, CURB_HEIGHT),
        ]
    n_isl = n_pole = 0
    if p.islands:
        for band in plan.bands:
            rows = [plan.rows[i] for i in band]
            y0 = min(min(r.y_entrance, r.y_back) for r in rows)
            y1 = max(max(r.y_entrance, r.y_back) for r in rows)
            xw = rows[0].x0
            xe = max(r.x0 + r.extent for r in rows)
            gap = 0.15
            for xa, xb in ((xw - p.island_width, xw - gap), (xe + gap, xe + p.island_width)):
                out.append(_box("island", n_isl, xa, y0, xb, y1, ISLAND_HEIGHT))
                n_isl += 1
                if p.lamp_posts:
                    out.append(_cyl("pole", n_pole, (xa + xb) / 2, (y0 + y1) / 2, 0.1, 6.0))
                    n_pole += 1
    if p.fences:
        k = 0
        x = 0.0
        while x < Lx - 1.0:
            seg = min(10.0, Lx - x)
            out.append(_box("fence", k, x, -cw - 1.5, x + seg - 0.3, -cw - 1.45, 1.8))
            x += seg
            k += 1
    sides = ("north", "east", "west", "south") if not p.fences else ("north", "east", "west")
    for b in range(p.buildings):
        side = sides[b % len(sides)]
        along = Lx if side in ("north", "south") else Ly
        blen = float(min(rng.uniform(10.0, 25.0), along))
        depth = float(rng.uniform(6.0, 12.0))
        gap = float(rng.uniform(3.0, 6.0))
        h = float(rng.uniform(4.0, 10.0))
        s0 = float(rng.uniform(0.0, along - blen))
        if side == "north":
            out.append(_box("building", b, s0, Ly + cw + gap, s0 + blen, Ly + cw + gap + depth, h))
        elif side == "south":
            out.append(_box("building", b, s0, -cw - gap - depth, s0 + blen, -cw - gap, h))
        elif side == "east":
            out.append(_box("building", b, Lx + cw + gap, s0, Lx + cw + gap + depth, s0 + blen, h))
        else:
            out.append(_box("building", b, -cw - gap - depth, s0, -cw - gap, s0 + blen, h))
    if p.trees:
        for k, y in enumerate(np.arange(4.0, Ly - 2.0, 8.0)):
            out.append(_cyl("tree", k, -cw - 2.5, float(y), 0.15, 2.5))
    return out


# --------------------------------------------------------------------------------------------- vehicles
_LETTERS = "ABCDEFGHJKLMNPRSTUVWXYZ"


def _plate(rng: np.random.Generator) -> str:
    letters = "".join(_LETTERS[i] for i in rng.integers(0, len(_LETTERS), 3))
    return f"{letters} {int(rng.integers(100, 10000)):04d}"


MAX_PROTRUSION = 0.6
"""[m] how far a vehicle may stick out of its stall's entrance into the aisle"""


def _fits(p: LotConfig, t: str, cls: str) -> bool:
    length, width, _, _ = VEHICLE_SIZES[cls]
    if t == "parallel":
        return length <= p.parallel_length - 0.5 and width <= p.parallel_width - 0.3
    if width > p.stall_width - 0.3:
        return False
    if t == "angled":
        # the rectangle's extent along the separators inside a parallelogram of angle θ
        need = length + width / math.tan(math.radians(p.angle_deg))
        return need + p.back_gap[1] <= p.angled_length + MAX_PROTRUSION
    return length + p.back_gap[1] <= p.stall_length + MAX_PROTRUSION


def _place(
    p: LotConfig,
    spot: Spot,
    cls: str,
    scale: float,
    over: bool,
    rng: np.random.Generator,
    shift: float | None = None,
):
    """Centre (2,) and yaw [rad] of a vehicle of ``cls`` in ``spot``; noise scaled by ``scale``.

    ``shift`` in [-1, 1] replaces the random lateral offset by that share of the free width.
    """
    vl, vw, _, _ = VEHICLE_SIZES[cls]
    psi = float(np.clip(rng.normal(0.0, math.radians(p.heading_noise_deg)), -0.2, 0.2)) * scale
    flip = bool(rng.random() < 0.5)
    if spot.type == "parallel":
        along = (spot.entrance[1] - spot.entrance[0]) / np.linalg.norm(spot.entrance[1] - spot.entrance[0])
        inward = spot.axis
        free = (p.parallel_length - vl) / 2
        if over:
            s = float(rng.choice([-1.0, 1.0])) * (free + rng.uniform(0.05, 0.3))
        else:
            s = float(np.clip(rng.normal(0.0, 2 * p.position_noise), -0.8 * free, 0.8 * free)) * scale
        if shift is not None:
            s = shift * 0.9 * free
        gap = float(rng.uniform(0.15, 0.35))
        t = p.parallel_width / 2 - vw / 2 - gap
        c = spot.center + s * along + t * inward
        yaw = math.atan2(along[1], along[0]) + (math.pi if flip else 0.0) + psi
        return c, yaw
    a = spot.axis
    n = np.array([-a[1], a[0]])
    free = (p.stall_width - vw) / 2
    if over:
        t = float(rng.choice([-1.0, 1.0])) * (free + rng.uniform(0.05, 0.25))
    else:
        t = float(np.clip(rng.normal(0.0, p.position_noise), -0.9 * free, 0.9 * free)) * scale
    if shift is not None:
        t = shift * 0.9 * free
    yaw = math.atan2(a[1], a[0]) + psi
    c0 = spot.center + t * n
    # slide along the axis so that the vehicle's rearmost corner is ``gap`` before the back line
    back = spot.polygon[np.argsort((spot.polygon - spot.center) @ a)[-2:]]
    bdir = (back[1] - back[0]) / np.linalg.norm(back[1] - back[0])
    nb = np.array([-bdir[1], bdir[0]])
    if nb @ a < 0:
        nb = -nb
    corners = box_corners(c0, yaw, vl, vw)
    d0 = float(np.max((corners - back[0]) @ nb))
    gap = float(rng.uniform(*p.back_gap))
    s = (-gap - d0) / float(a @ nb)
    c = c0 + s * a
    return c, yaw + (math.pi if flip else 0.0)


def park_vehicle(p: LotConfig, spot: Spot, avoid: list, rng: np.random.Generator):
    """Draw and park one vehicle in ``spot``: (class, centre (2,) [m], yaw [rad], footprint shapely Polygon).

    The class is drawn from ``p.vehicle_classes`` among those that fit the stall (stall size from ``p``);
    the placement keeps >= 5 cm from every shapely geometry in ``avoid`` (redrawn with less noise, then at
    fixed lateral shifts, then with the narrowest class). Raises ConfigError if nothing fits.
    """
    from shapely.geometry import Polygon

    classes = [c for c in p.vehicle_classes if _fits(p, spot.type, c)]
    if not classes:
        raise ConfigError(
            f"lot: no vehicle class in {list(p.vehicle_classes)} fits a {spot.type} stall of this size"
        )
    weights = np.array([VEHICLE_SIZES[c][3] for c in classes])
    cls = classes[int(rng.choice(len(classes), p=weights / weights.sum()))]
    over = bool(rng.random() < p.over_line_prob)
    # random placements with less and less noise, then deterministic lateral shifts, then the narrowest class
    narrow = min(classes, key=lambda c: VEHICLE_SIZES[c][1])
    tries = [(cls, sc, None) for sc in (1.0, 1.0, 0.5, 0.25)]
    tries += [(k, 0.0, sh) for k in (cls, narrow) for sh in (0.0, -0.5, 0.5, -1.0, 1.0)]
    for attempt, (cls, scale, shift) in enumerate(tries):
        c, yaw = _place(p, spot, cls, scale, over and attempt < 2, rng, shift)
        vl, vw, _, _ = VEHICLE_SIZES[cls]
        poly = Polygon(box_corners(c, yaw, vl, vw))
        if all(poly.distance(q) >= 0.05 for q in avoid):
            return cls, c, yaw, poly
    raise ConfigError(f"lot: cannot park a vehicle in spot {spot.id} without touching a neighbour")


def vehicle_looks(rng: np.random.Generator) -> tuple[tuple[float, float, float], str]:
    """(rgb colour, licence plate text) of a vehicle, in this draw order."""
    colour = VEHICLE_COLOURS[int(rng.integers(len(VEHICLE_COLOURS)))]
    return colour, _plate(rng)


def _vehicles(
    p: LotConfig, spots: list[Spot], statics: list[Static], rng: np.random.Generator
) -> list[Vehicle]:
    from shapely.geometry import Polygon

    if p.occupied is not None:
        occ = set(p.occupied)
        chosen = [s for s in spots if s.id in occ]
    else:
        chosen = [s for s in spots if rng.random() < p.occupancy]
    obstacles = [Polygon(s.footprint) for s in statics if s.kind in ("curb", "island", "pole", "tree")]
    placed: list[Polygon] = []
    out: list[Vehicle] = []
    for spot in chosen:
        cls, c, yaw, poly = park_vehicle(p, spot, placed + obstacles, rng)
        vl, vw, vh, _ = VEHICLE_SIZES[cls]
        placed.append(poly)
        colour, plate = vehicle_looks(rng)
        plates = ("front", "back") if p.plates == "both" else (p.plates,)
        out.append(
            Vehicle(
                f"V{len(out) + 1:03d}",
                spot.id,
                np.asarray(c, float),
                float(yaw),
                vl,
                vw,
                vh,
                cls,
                plate,
                colour,
                plates,
            )
        )
    return out


# --------------------------------------------------------------------------------------------- entry
# --------------------------------------------------------------------------------------------- random lots
RANDOM_TYPE_WEIGHTS: dict[str, float] = {
    "perpendicular": 0.25,
    "angled": 0.25,
    "parallel": 0.3,
    "cluster2x2": 0.2,
}
"""How often a band of a ``random`` lot is of each type"""

RANDOM_ATTEMPTS = 20
"""draws of a ``random`` lot before giving up (a draw whose vehicles or route do not fit is drawn again)"""


def _min_angled_length(angle_deg: float, cls: str, back_gap: float) -> float:
    """[m] the shortest angled stall (along its separators) that takes vehicle class ``cls`` (see _fits)."""
    length, width, _, _ = VEHICLE_SIZES[cls]
    return length + width / math.tan(math.radians(angle_deg)) + back_gap - MAX_PROTRUSION


def sample_lot_params(base: LotConfig, rng: np.random.Generator) -> LotConfig:
    """One lot's parameters drawn from wide ranges: the ``random`` layout.

    Per band (two rows back to back, or a last single row against the north curb) a type (weights
    :data:`RANDOM_TYPE_WEIGHTS`; the second row of a band the same type, or another, half the time; 2×2
    cluster rows always come as a band of two) and a length of 2–7 perpendicular stalls, in whole stalls
    of each row's type (a cluster band of one pair is an isolated 2×2 cluster; two perpendicular rows back
    to back are at least three stalls long, or they would be one); 1–4 rows. Per lot: the
    angle (30–80°) and the stall sizes (perpendicular 2.4–3.0 × 4.8–6.2 m; angled 2.4–3.0 m wide and
    long enough for a sedan; parallel 6.0–7.6 × 2.2–2.8 m; cluster gaps 0.8–2.0 m), paint (0.08–0.18 m
    wide; white, yellow, or a colour per row; double separators a quarter of the time; end separators
    missing a fifth of the time, rows then at least two stalls long and with their back line; back lines
    otherwise missing a fifth of the time), aisles (6.0–7.5 m; cross aisles 7.5–9.5 m),
    structure (curbs, islands 0.8–2.0 m wide, lamp posts, 0–3 buildings, fences, trees, each on or off),
    occupancy 0.15–0.95 and the placement noise (lateral 0.03–0.25 m, heading 0.5–5°, 0–30 % of the
    vehicles over a line, back gaps). The route settings, vehicle classes and plates are ``base``'s.
    Appearance (wear, light) is the scenario's ``appearance``.
    """
    u = rng.uniform
    sizes = dict(
        stall_width=float(u(2.4, 3.0)),
        stall_length=float(u(4.8, 6.2)),
        angle_deg=float(u(30.0, 80.0)),
        parallel_width=float(u(2.2, 2.8)),
        parallel_length=float(u(6.0, 7.6)),
        cluster_gap=float(u(0.8, 2.0)),  # wider than any double line: a narrower gap reads as one
    )
    gap_lo = float(u(0.05, 0.2))
    back_gap = (gap_lo, gap_lo + float(u(0.1, 0.3)))
    need = _min_angled_length(sizes["angle_deg"], "sedan", back_gap[1])
    sizes["angled_length"] = float(np.clip(u(need, need + 1.2), 5.0, 8.2))
    probe = LotConfig.model_construct(**{**LotConfig().model_dump(), **sizes})
    # a row without end separators needs its back line (and a stall beside each end's separator) for its
    # end stalls to leave a trace in the paint
    end_lines = bool(rng.random() < 0.8)
    back_lines = bool(not end_lines or rng.random() < 0.8)
    types = list(RANDOM_TYPE_WEIGHTS)
    w = np.array(list(RANDOM_TYPE_WEIGHTS.values()))
    n_rows = int(rng.choice([1, 2, 3, 4], p=[0.1, 0.35, 0.3, 0.25]))
    row_types: list[str] = []
    row_spots: list[int] = []
    while len(row_types) < n_rows:
        pair = len(row_types) + 1 < n_rows
        t0 = str(rng.choice(types, p=w / w.sum()))
        if t0 == "cluster2x2" and not pair:
            t0 = "perpendicular"
        band = [t0, t0] if pair else [t0]
        if pair and t0 != "cluster2x2" and rng.random() < 0.5:
            band[1] = str(rng.choice([t for t in types if t != "cluster2x2"]))
        length = float(u(2.0, 7.0)) * sizes["stall_width"]  # the band's length [m] in perpendicular stalls
        for t in band:
            # two perpendicular rows back to back two stalls long are a 2×2 cluster
            least = 3 if band == ["perpendicular", "perpendicular"] else 1 if end_lines else 2
            n = max(least, int(round(length / _pitch(probe, t))))
            row_types.append(t)
            row_spots.append(max(n - n % 2, 2) if t == "cluster2x2" else n)
    line_width = float(u(0.08, 0.18))
    colour = str(rng.choice(["white", "yellow"], p=[0.6, 0.4]))
    row_colors = None
    if rng.random() < 0.25:
        row_colors = tuple(str(c) for c in rng.choice(["white", "yellow"], size=n_rows))
    single = len(set(row_types)) == 1
    data = dict(
        layout=row_types[0] if single else "mixed",
        row_types=None if single else tuple(row_types),
        rows=n_rows,
        spots_per_row=row_spots[0],
        row_spots=tuple(row_spots),
        **sizes,
        line_width=line_width,
        line_color=colour,
        row_colors=row_colors,
        double_lines=bool(rng.random() < 0.25),
        double_line_gap=float(u(max(0.25, 2.5 * line_width), 0.5)),
        end_lines=end_lines,
        back_lines=back_lines,
        aisle_width=float(u(6.0, 7.5)),
        end_aisle_width=float(u(7.5, 9.5)),
        occupancy=float(u(0.15, 0.95)),
        position_noise=float(u(0.03, 0.25)),
        heading_noise_deg=float(u(0.5, 5.0)),
        over_line_prob=float(u(0.0, 0.3)),
        back_gap=back_gap,
        curbs=bool(rng.random() < 0.8),
        islands=bool(rng.random() < 0.6),
        island_width=float(u(0.8, 2.0)),
        lamp_posts=bool(rng.random() < 0.7),
        buildings=int(rng.integers(0, 4)),
        fences=bool(rng.random() < 0.7),
        trees=bool(rng.random() < 0.3),
    )
    keep = (
        "vehicle_classes",
        "plates",
        "route_offset",
        "route_turn_radius",
        "route_clearance",
        "route_spacing",
    )
    return LotConfig(**data, **{k: getattr(base, k) for k in keep})


def _random_lot(params: LotConfig, rng: np.random.Generator) -> Lot:
    last: ConfigError | None = None
    for _ in range(RANDOM_ATTEMPTS):
        drawn = sample_lot_params(params, rng)
        try:
            return generate_lot(drawn, rng)
        except ConfigError as err:  # a vehicle or the route does not fit this draw: draw again
            last = err
    raise ConfigError(f"lot: no random lot in {RANDOM_ATTEMPTS} draws (last: {last})")


def generate_lot(params: LotConfig, rng: np.random.Generator) -> Lot:
    """Build the lot described by ``params``; all randomness from ``rng``. Raises ConfigError if impossible.

    Layout ``random``: the parameters are drawn from ``rng`` first (:func:`sample_lot_params`); the lot's
    ``params`` are the drawn ones."""
    if params.layout == "random":
        return _random_lot(params, rng)
    try:
        plan = _plan(params)
    except ValueError as err:  # params built without validation (model_construct)
        raise ConfigError(f"lot: {err}") from None
    spots: list[Spot] = []
    markings: list[Marking] = []
    for r in plan.rows:
        spots += _row_spots(params, r)
        markings += _row_markings(params, r)
    markings += _back_lines(params, plan)
    statics = _statics(params, plan, rng)
    vehicles = _vehicles(params, spots, statics, rng)
    bounds = (0.0, 0.0, float(plan.length), float(plan.width))
    route, start = lot_route(params, spots, vehicles, statics, bounds)
    return Lot(params, tuple(markings), tuple(spots), tuple(vehicles), tuple(statics), bounds, route, start)


def lot_route(
    params: LotConfig, spots, vehicles, statics, bounds: tuple[float, float, float, float]
) -> tuple[np.ndarray, Pose2]:
    """(route (N,2) [m], start pose) of a lot's patrol past ``spots``, clear of ``vehicles`` and ``statics``
    (used by :func:`generate_lot`, and by ``sim.world.timeline`` for a lot whose vehicles changed)."""
    from sim.world.route import Pass, propose_route, row_passes

    passes = row_passes(spots, params.route_offset, lead=1.0)
    if len(passes) % 2 == 1:
        # an odd pass count ends eastwards: come back west along the south side of aisle 0
        y = params.route_offset
        passes.append(
            Pass((bounds[2] - params.end_aisle_width / 2, y), (params.end_aisle_width, y), transit=True)
        )
    route, start = propose_route(
        passes,
        obstacles=[v.footprint() for v in vehicles] + [s.footprint for s in statics],
        keep_out=[s.polygon for s in spots],
        bounds=bounds,
        radius=params.route_turn_radius,
        clearance=params.route_clearance,
        spacing=params.route_spacing,
        names=[f"vehicle {v.id!r}" for v in vehicles] + [f"{s.kind} {s.id!r}" for s in statics],
    )
    return route, start
