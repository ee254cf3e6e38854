"""Geometry checks of a read layout (docs/layout.md): shapes, overlaps, spots inside the paved area, and
the rectangle fit that makes vehicles, islands, buildings and fences canonical."""

from __future__ import annotations

import math

import numpy as np

from perception.geometry import box_corners
from robot.config import ConfigError
from sim.world.layout.read import LAYOUT_KINDS, Item, Layout, snap, snap_yaw

RECT_TOL = 0.02
"""[m] how far a rectangle's corners may be from the fitted rectangle"""


OVERLAP_TOL = 0.01
"""[m²] spot (and vehicle) overlaps larger than this are errors"""


INSIDE_TOL = 0.05
"""[m] how far paint / spots / vehicles may reach outside the ``lot`` polygon"""


# ---------------------------------------------------------------------------------------- geometry checks
def _shape(it: Item):
    from shapely.geometry import LineString, Point, Polygon

    if LAYOUT_KINDS[it.kind] == "Polygon":
        return Polygon(it.xy)
    if LAYOUT_KINDS[it.kind] == "Point":
        return Point(it.xy[0])
    return LineString(it.xy)


def check_geometry(lay: Layout) -> None:
    from shapely.strtree import STRtree

    for it in lay.items:
        g = _shape(it)
        if LAYOUT_KINDS[it.kind] == "Polygon":
            if len(it.xy) < 3 or not g.is_valid or g.area <= 1e-6:
                raise ConfigError(f"{it.name}: self-intersecting or degenerate polygon")
        elif LAYOUT_KINDS[it.kind] == "LineString":
            if len(it.xy) < 2 or g.length < 0.01:
                raise ConfigError(f"{it.name}: {it.kind} is shorter than 1 cm")
            if it.kind != "route" and not g.is_simple:
                raise ConfigError(f"{it.name}: self-intersecting {it.kind}")
        if it.kind == "spot" and len(it.xy) != 4:
            raise ConfigError(f"{it.name}: a spot needs 4 corners, got {len(it.xy)}")
        if it.kind in ("vehicle", "island", "building", "fence"):
            fit_rectangle(it)
        if it.kind == "marking" and "/" in it.id:
            raise ConfigError(f"{it.name}: marking ids cannot contain '/'")
    for kind in ("spot", "vehicle"):
        its = lay.of(kind)
        polys = [_shape(it) for it in its]
        tree = STRtree(polys)
        for a, pa in enumerate(polys):
            for b in tree.query(pa):
                b = int(b)
                if b > a and pa.intersection(polys[b]).area > OVERLAP_TOL:
                    raise ConfigError(
                        f"{its[b].name}: {kind} overlaps {its[a].kind} {its[a].id!r} "
                        f"({pa.intersection(polys[b]).area:.2f} m²)"
                    )
    lots = lay.of("lot")
    if len(lots) > 1:
        raise ConfigError(f"{lots[1].name}: a layout has at most one lot polygon")
    if len(lay.of("route")) > 1:
        raise ConfigError(f"{lay.of('route')[1].name}: a layout has at most one route")
    if lots:
        area = _shape(lots[0]).buffer(INSIDE_TOL)
        for it in lay.of("marking", "spot", "vehicle", "route"):
            if not area.covers(_shape(it)):
                what = {"marking": "marking", "spot": "spot", "vehicle": "vehicle", "route": "route"}[it.kind]
                raise ConfigError(f"{it.name}: {what} lies outside the lot polygon {lots[0].id!r}")
    spots = {it.id for it in lay.of("spot")}
    for it in lay.of("vehicle"):
        sid = it.props.get("spot_id")
        if sid is not None and str(sid) not in spots:
            raise ConfigError(f"{it.name}: spot_id {sid!r} is not a spot of this layout")


def fit_rectangle(it: Item) -> tuple[np.ndarray, float, float, float]:
    """(centre (2,) [m], yaw [rad], length [m], width [m]) of a 4-corner ring; the first edge is the
    length direction (a vehicle's right side, rear to front). Snapped; ConfigError if not a rectangle."""
    xy = it.raw
    if len(xy) != 4:
        raise ConfigError(f"{it.name}: a {it.kind} must be a rectangle (4 corners), got {len(xy)} corners")
    c = xy.mean(axis=0)
    u = ((xy[1] - xy[0]) + (xy[2] - xy[3])) / 2
    v = ((xy[3] - xy[0]) + (xy[2] - xy[1])) / 2
    length, width = float(np.linalg.norm(u)), float(np.linalg.norm(v))
    yaw = math.atan2(u[1], u[0]) if length >= width else math.atan2(v[1], v[0]) - math.pi / 2
    c, yaw, length, width = snap(c), snap_yaw(yaw), float(snap(length)), float(snap(width))
    err = float(np.max(np.linalg.norm(box_corners(c, yaw, length, width) - xy, axis=1)))
    if err > RECT_TOL:
        raise ConfigError(f"{it.name}: a {it.kind} must be a rectangle (a corner is {err:.3f} m off)")
    return c, yaw, length, width
