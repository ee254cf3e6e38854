"""A lot from a surveyed layout in the shared GeoJSON schema (the format is docs/layout.md).

``lot_from_geojson(source, params, rng) -> Lot`` reads ``marking`` LineStrings, ``spot`` Polygons (optional
``occupied``, ``entrance``), optional ``vehicle`` footprints, the structure kinds ``curb`` (LineString),
``island`` / ``building`` / ``fence`` (rectangular Polygons), ``pole`` / ``tree`` (Points), an optional
``lot`` Polygon (the paved area) and an optional ``route`` LineString. ``params`` (the scenario's
``LotConfig``) supplies what the file leaves open: occupancy of spots without ``occupied``, vehicle classes
and placement noise (vehicles are parked by :func:`sim.world.lot.park_vehicle`, as the generator does),
and the route settings (the route is planned by :mod:`sim.world.route` when the file has none).

Everything is checked before a Lot is built; a problem raises :class:`robot.config.ConfigError` with one
line naming the source, the feature (its ``id``, or ``#<index>`` in the file) and the problem.

Canonical geometry (what makes export → import a fixed point, so the MJCF is byte-identical): positions
are snapped to a ``GRID`` of 0.1 mm in the map frame; rectangles (vehicles, islands, buildings, fences) are
fitted as centre + yaw + size, the centre and size snapped to ``GRID`` and the yaw to ``2π / YAW_STEPS``;
the route's start pose is its first waypoint heading to the second. Three independent streams are spawned
from ``rng``: occupancy (one draw per spot, always), placement, and looks (colour and plate, one pair per
vehicle, always) — so vehicles read from a file and vehicles parked by the generator draw the same looks."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mapping import geojson
from mapping.geo import LocalProjection
from robot.config import ConfigError
from sim.world.lot import (
    CURB_HEIGHT,
    ISLAND_HEIGHT,
    VEHICLE_SIZES,
)

STRUCTURE_KINDS: dict[str, str] = {
    "curb": "LineString",
    "island": "Polygon",
    "pole": "Point",
    "building": "Polygon",
    "fence": "Polygon",
    "tree": "Point",
}


LAYOUT_KINDS: dict[str, str] = {
    "marking": "LineString",
    "spot": "Polygon",
    "vehicle": "Polygon",
    "path": "LineString",
    **STRUCTURE_KINDS,
    "lot": "Polygon",
    "route": "LineString",
}
"""kind → GeoJSON geometry type; ``path`` (a robot trajectory in map files) is accepted and ignored"""


DEFAULT_HEIGHT = {"curb": CURB_HEIGHT, "island": ISLAND_HEIGHT, "pole": 6.0, "fence": 1.8, "tree": 2.5}
"""[m] heights when ``height_m`` is absent (a building needs one)"""


DEFAULT_DIAMETER = {"pole": 0.2, "tree": 0.3}
"""[m] when ``diameter_m`` is absent"""


LINE_COLOURS = ("white", "yellow")


GRID = 1e-4
"""[m] positions and sizes are snapped to this grid"""


YAW_STEPS = 2**18
"""rectangle yaws are snapped to multiples of 2π / YAW_STEPS [rad] (~2.4e-5 rad)"""


MAX_RANGE = 5000.0
"""[m] features farther than this from the origin are rejected (projected coordinates, wrong origin)"""


CRS84 = (
    "urn:ogc:def:crs:OGC:1.3:CRS84",
    "urn:ogc:def:crs:OGC::CRS84",
    "EPSG:4326",
    "urn:ogc:def:crs:EPSG::4326",
)


# --------------------------------------------------------------------------------------------- parsed layout
@dataclass(frozen=True, eq=False)
class Item:
    """One feature of a layout in local metres: ``xy`` (N,2) [m] snapped to ``GRID`` (polygon rings open,
    CCW), ``raw`` the same unsnapped (rectangles are fitted to it), ``props`` as in the file, ``name`` the
    feature's label in messages, ``index`` its position in the file."""

    kind: str
    id: str
    xy: np.ndarray
    raw: np.ndarray
    props: dict[str, Any]
    name: str
    index: int


@dataclass(frozen=True, eq=False)
class Layout:
    """A checked layout: its projection (the file's origin), items per kind, and the source label."""

    proj: LocalProjection
    items: tuple[Item, ...]
    source: str

    def of(self, *kinds: str) -> list[Item]:
        return [it for it in self.items if it.kind in kinds]


def snap(xy) -> np.ndarray:
    """Positions [m] on the 0.1 mm grid (and -0.0 → 0.0)."""
    return np.round(np.asarray(xy, float), 4) + 0.0


def snap_yaw(yaw: float) -> float:
    """Yaw [rad] on the 2π / YAW_STEPS grid, in (-π, π]."""
    step = 2 * math.pi / YAW_STEPS
    k = int(round(yaw / step)) % YAW_STEPS
    if k > YAW_STEPS // 2:
        k -= YAW_STEPS
    return k * step + 0.0


def _load(source) -> tuple[dict[str, Any], str]:
    if isinstance(source, dict):
        return source, "<layout>"
    text = str(source)
    if isinstance(source, Path) or not text.lstrip().startswith("{"):
        path = Path(source)
        label = str(path)
        if not path.is_file():
            raise ConfigError(f"{label}: no such layout file")
        try:
            text = path.read_text()
        except (OSError, UnicodeDecodeError) as err:
            raise ConfigError(f"{label}: cannot read ({err})") from None
    else:
        label = "<layout>"
    try:
        data = json.loads(text)
    except json.JSONDecodeError as err:
        raise ConfigError(f"{label}: not JSON ({err})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{label}: not a GeoJSON FeatureCollection")
    return data, label


def _origin(fc: dict[str, Any], label: str) -> tuple[float, float]:
    if fc.get("type") != "FeatureCollection":
        raise ConfigError(f"{label}: not a GeoJSON FeatureCollection (type is {fc.get('type')!r})")
    crs = fc.get("crs")
    if crs is not None:
        name = (crs.get("properties") or {}).get("name") if isinstance(crs, dict) else crs
        if name not in CRS84:
            raise ConfigError(
                f"{label}: crs {name!r} is not WGS84 lon/lat (RFC 7946 coordinates are CRS84 degrees)"
            )
    o = fc.get("origin")
    if not isinstance(o, dict) or not {"lat", "lon"} <= set(o):
        raise ConfigError(
            f"{label}: missing origin {{lat, lon}} (the WGS84 position of the map frame's origin)"
        )
    try:
        lat, lon = float(o["lat"]), float(o["lon"])
    except (TypeError, ValueError):
        raise ConfigError(f"{label}: origin {o} is not a pair of numbers") from None
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        raise ConfigError(f"{label}: origin {o} is not a WGS84 lat/lon")
    return lat, lon


def layout_origin(source) -> tuple[float, float]:
    """(lat, lon) [deg] of a layout's ``origin``; ConfigError if the file is unreadable or has none."""
    fc, label = _load(source)
    return _origin(fc, label)


def _num(
    p: dict, key: str, name: str, lo: float, hi: float, default=None, required: bool = False
) -> float | None:
    v = p.get(key)
    if v is None:
        if required:
            raise ConfigError(f"{name}: needs {key}")
        return default
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not (lo < v <= hi):
        raise ConfigError(f"{name}: {key} must be a number in ({lo}, {hi}], got {v!r}")
    return float(v)


def _check_props(kind: str, p: dict, name: str) -> None:
    if kind == "marking":
        _num(p, "width_m", name, 0.0, 1.0, required=True)
        if p.get("color") not in LINE_COLOURS:
            raise ConfigError(f"{name}: marking color must be one of {LINE_COLOURS}, got {p.get('color')!r}")
    elif kind == "spot":
        if "occupied" in p and p["occupied"] is not None and not isinstance(p["occupied"], bool):
            raise ConfigError(f"{name}: occupied must be true, false or absent, got {p['occupied']!r}")
    elif kind == "vehicle":
        _num(p, "height_m", name, 0.3, 5.0)
        if "size_class" in p and p["size_class"] not in VEHICLE_SIZES:
            raise ConfigError(
                f"{name}: size_class must be one of {tuple(VEHICLE_SIZES)}, got {p['size_class']!r}"
            )
        rgb = p.get("rgb")
        if rgb is not None and not (
            isinstance(rgb, list)
            and len(rgb) == 3
            and all(isinstance(c, (int, float)) and 0 <= c <= 1 for c in rgb)
        ):
            raise ConfigError(f"{name}: rgb must be three numbers in [0, 1], got {rgb!r}")
        if "plate" in p and not isinstance(p["plate"], str):
            raise ConfigError(f"{name}: plate must be a string")
    elif kind in STRUCTURE_KINDS:
        _num(p, "height_m", name, 0.0, 500.0, required=kind == "building")
        if kind == "curb":
            _num(p, "width_m", name, 0.0, 5.0)
        if kind in ("pole", "tree"):
            _num(p, "diameter_m", name, 0.0, 10.0)


def read_layout(source) -> Layout:
    """Parse and check a layout (path, JSON text or dict); ConfigError naming the feature on any problem."""
    fc, label = _load(source)
    lat, lon = _origin(fc, label)
    feats = fc.get("features")
    if not isinstance(feats, list):
        raise ConfigError(f"{label}: features must be a list")
    proj = LocalProjection(lat, lon)
    items: list[Item] = []
    seen: dict[tuple[str, str], int] = {}
    for i, f in enumerate(feats):
        try:
            item = _read_feature(f, i, proj, lat, lon)
        except ConfigError as err:
            raise ConfigError(f"{label}: {err}") from None
        if item is None:
            continue
        key = (item.kind if item.kind not in STRUCTURE_KINDS else "structure:" + item.kind, item.id)
        if key in seen:
            raise ConfigError(f"{label}: {item.name}: duplicate {item.kind} id (also feature #{seen[key]})")
        seen[key] = i
        items.append(item)
    lay = Layout(proj, tuple(items), label)
    from sim.world.layout.checks import check_geometry  # the checks need Layout: imported here, not above

    try:
        check_geometry(lay)
    except ConfigError as err:
        raise ConfigError(f"{label}: {err}") from None
    return lay


def _read_feature(f, i: int, proj: LocalProjection, lat: float, lon: float) -> Item | None:
    if not isinstance(f, dict) or f.get("type") != "Feature":
        raise ConfigError(f"feature #{i}: not a GeoJSON Feature")
    p = f.get("properties")
    if not isinstance(p, dict):
        raise ConfigError(f"feature #{i}: has no properties")
    raw_id = p.get("id", f.get("id"))
    fid = None if raw_id is None else str(raw_id)
    name = f"feature {fid!r}" if fid is not None else f"feature #{i}"
    kind = p.get("kind")
    if kind not in LAYOUT_KINDS:
        raise ConfigError(f"{name}: unknown kind {kind!r} (known: {', '.join(LAYOUT_KINDS)})")
    g = f.get("geometry")
    if not isinstance(g, dict) or g.get("type") != LAYOUT_KINDS[kind]:
        got = g.get("type") if isinstance(g, dict) else None
        raise ConfigError(f"{name}: a {kind} must be a {LAYOUT_KINDS[kind]}, got {got}")
    if kind == "path":
        return None
    # ring / coordinate checks of the shared schema, on a copy relabelled as a base kind of the same geometry
    if g["type"] == "Point":
        c = g.get("coordinates")
        if not (isinstance(c, list) and len(c) >= 2 and all(isinstance(v, (int, float)) for v in c[:2])):
            raise ConfigError(f"{name}: bad Point coordinates {c!r}")
        if not (abs(c[0]) <= 180 and abs(c[1]) <= 90):
            raise ConfigError(f"{name}: coordinates are not WGS84 lon/lat degrees")
        coords = [c]
    else:
        base = {"spot": "spot", "marking": "marking"}.get(
            kind, "vehicle" if g["type"] == "Polygon" else "path"
        )
        props = {**p, "kind": base, "id": fid if fid is not None else f"#{i}"}
        if base == "spot":
            props["occupied"] = bool(p.get("occupied") or False)
        errs = geojson.problems(
            {
                "type": "FeatureCollection",
                "origin": {"lat": lat, "lon": lon},
                "features": [{"type": "Feature", "geometry": g, "properties": props}],
            }
        )
        # RFC 7946 §3.1.6: parsers should not reject rings against the right-hand rule; they are reoriented
        errs = [e for e in errs if "counter-clockwise" not in e and "interior ring is not clockwise" not in e]
        if not errs and g["type"] == "Polygon" and not _simple_ring(g["coordinates"][0]):
            errs = [f"{name}: self-intersecting polygon"]
        if errs:
            msg = errs[0].split(": ", 1)[1] if ": " in errs[0] else errs[0]
            msg = msg.replace(
                "coordinates are not lon/lat degrees", "coordinates are not WGS84 lon/lat degrees"
            )
            raise ConfigError(f"{name}: {msg}")
        coords = g["coordinates"][0] if g["type"] == "Polygon" else g["coordinates"]
        if g["type"] == "Polygon" and len(g["coordinates"]) > 1:
            raise ConfigError(f"{name}: polygons with holes are not supported")
    _check_props(kind, p, name)
    ll = np.array([c[:2] for c in coords], float)
    xy = proj.to_local(ll)
    far = float(np.max(np.hypot(xy[:, 0], xy[:, 1])))
    if not np.isfinite(far) or far > MAX_RANGE:
        raise ConfigError(
            f"{name}: {far / 1000:.1f} km from the origin (projected coordinates or a wrong origin?)"
        )
    if g["type"] == "Polygon":
        xy = geojson.ccw_ring(xy)
    if kind == "spot" and p.get("entrance") is not None:
        e = p["entrance"]
        if not (isinstance(e, list) and len(e) == 2 and all(isinstance(q, list) and len(q) >= 2 for q in e)):
            raise ConfigError(f"{name}: entrance must be two [lon, lat] positions")
        if not all(abs(q[0]) <= 180 and abs(q[1]) <= 90 for q in e):
            raise ConfigError(f"{name}: entrance coordinates are not WGS84 lon/lat degrees")
    auto = {"marking": "M", "spot": "S", "vehicle": "", "lot": "lot", "route": "route"}.get(kind, "")
    return Item(
        kind,
        fid if fid is not None else (f"{auto}{i:03d}" if kind in ("marking", "spot") else (auto or str(i))),
        snap(xy),
        xy,
        dict(p),
        name,
        i,
    )


def _simple_ring(ring) -> bool:
    from shapely.geometry import Polygon

    return bool(Polygon([c[:2] for c in ring]).is_valid)
