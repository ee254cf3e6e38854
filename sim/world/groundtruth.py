"""Ground truth of a lot in the shared GeoJSON schema (docs/architecture.md, Outputs),
and the route beside it.

``groundtruth.geojson``: markings (design centre lines; wear gaps are appearance, not ground truth),
spots (type, occupied, entrance), vehicles (footprint, ``vehicle_id``). The patrol route is not part of
the schema: it goes into ``route.json`` (``{"frame": "map", "closed": true, "start": {x, y, yaw},
"waypoints": [[x, y], ...]}`` in metres / radians).

:func:`layout_collection` is the same collection plus the extra kinds of the layout format
(docs/layout.md): structure (``curb`` LineStrings, ``island`` / ``building`` / ``fence`` Polygons, ``pole`` /
``tree`` Points, each with ``height_m``), the paved ``lot`` Polygon and the ``route`` LineString, and vehicle
``spot_id`` / ``height_m`` / ``size_class``; ``sim.world.layout`` reads it back to the same world.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from mapping import geojson
from mapping.geo import LocalProjection
from perception.geometry import Pose2
from robot.config import ConfigError
from sim.world.lot import Lot


def groundtruth_collection(lot: Lot, proj: LocalProjection) -> dict[str, Any]:
    """The FeatureCollection of ``lot`` (map frame = local ENU at ``proj``'s origin)."""
    occupied = {v.spot_id for v in lot.vehicles if v.spot_id is not None}
    feats = [geojson.marking_feature(m.id, m.p0, m.p1, m.width, m.color, proj) for m in lot.markings]
    feats += [
        geojson.spot_feature(s.id, s.polygon, s.type, s.id in occupied, proj, entrance=s.entrance)
        for s in lot.spots
    ]
    feats += [geojson.vehicle_feature(v.id, v.footprint(), proj, vehicle_id=v.id) for v in lot.vehicles]
    return geojson.feature_collection(feats, proj)


def groundtruth_text(lot: Lot, proj: LocalProjection) -> str:
    return geojson.dumps(groundtruth_collection(lot, proj))


def route_text(lot: Lot) -> str:
    """``route.json`` content (stable text)."""
    data = {
        "frame": "map",
        "closed": True,
        "start": {"x": round(lot.start.x, 6), "y": round(lot.start.y, 6), "yaw": round(lot.start.yaw, 9)},
        "waypoints": [[round(float(x), 6), round(float(y), 6)] for x, y in lot.route],
    }
    return json.dumps(data, indent=0) + "\n"


def read_route(path: str | Path) -> tuple[np.ndarray, Pose2]:
    """``route.json`` → (waypoints (N,2) [m, map], start pose); the inverse of :func:`route_text`."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
        wp = np.asarray(data["waypoints"], float).reshape(-1, 2)
        st = data["start"]
        start = Pose2(float(st["x"]), float(st["y"]), float(st["yaw"]))
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ConfigError(f"{path}: not a route file ({err})") from None
    if data.get("frame") != "map" or len(wp) < 2:
        raise ConfigError(f"{path}: a route needs frame 'map' and at least 2 waypoints")
    return wp, start


def write_groundtruth(folder: str | Path, lot: Lot, proj: LocalProjection) -> Path:
    """Write ``groundtruth.geojson`` and ``route.json`` into ``folder`` atomically; returns the GeoJSON
    path."""
    from sim.runs.outputs import atomic_write_text

    folder = Path(folder)
    atomic_write_text(folder / "route.json", route_text(lot))
    return atomic_write_text(folder / "groundtruth.geojson", groundtruth_text(lot, proj))


def _relabel(feature: dict[str, Any], kind: str, **props) -> dict[str, Any]:
    """A feature built by a shared-schema builder, given another ``kind`` (the layout's extra kinds)."""
    feature["properties"] = {"kind": kind, "id": feature["id"], **props}
    return feature


def structure_feature(s, proj: LocalProjection) -> dict[str, Any]:
    """A ``sim.world.lot.Static`` as a layout feature with id ``<kind>-<id>``: boxes of kind curb as their
    centre line along the long side (``width_m``), other boxes as footprint Polygons, cylinders as Points
    (``diameter_m``); all with ``height_m``."""
    import math

    fid = f"{s.kind}-{s.id}"
    if s.shape == "cylinder":
        f = geojson.path_feature(fid, [s.center, s.center], proj)
        f["geometry"] = {"type": "Point", "coordinates": f["geometry"]["coordinates"][0]}
        return _relabel(f, s.kind, height_m=float(s.height), diameter_m=float(s.size[0]))
    if s.kind == "curb":
        length, width, yaw = (
            (s.size[0], s.size[1], s.yaw)
            if s.size[0] >= s.size[1]
            else (s.size[1], s.size[0], s.yaw + math.pi / 2)
        )
        d = np.array([math.cos(yaw), math.sin(yaw)]) * (length / 2)
        f = geojson.path_feature(fid, [s.center - d, s.center + d], proj)
        return _relabel(f, "curb", width_m=float(width), height_m=float(s.height))
    return _relabel(geojson.vehicle_feature(fid, s.footprint, proj), s.kind, height_m=float(s.height))


def layout_collection(lot: Lot, proj: LocalProjection) -> dict[str, Any]:
    """The ground truth plus structure, the paved area and the route: an importable layout
    (docs/layout.md)."""
    fc = groundtruth_collection(lot, proj)
    by_id = {v.id: v for v in lot.vehicles}
    for f in fc["features"]:
        if f["properties"]["kind"] == "vehicle":
            v = by_id[f["id"]]
            extra = {} if v.spot_id is None else {"spot_id": v.spot_id}
            f["properties"].update(extra, height_m=float(v.height), size_class=v.size_class)
    feats = fc["features"]
    feats += [structure_feature(s, proj) for s in lot.statics]
    x0, y0, x1, y1 = lot.bounds
    feats.append(
        _relabel(geojson.vehicle_feature("lot", [[x0, y0], [x1, y0], [x1, y1], [x0, y1]], proj), "lot")
    )
    feats.append(_relabel(geojson.path_feature("route", lot.route, proj), "route"))
    return fc


def layout_text(lot: Lot, proj: LocalProjection) -> str:
    return geojson.dumps(layout_collection(lot, proj))
