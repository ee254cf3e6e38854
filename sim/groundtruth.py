"""Ground truth of a lot in the shared GeoJSON schema (DESIGN.md §11), and the route beside it.

``groundtruth.geojson``: markings (design centre lines; wear gaps are appearance, not ground truth),
spots (type, occupied, entrance), vehicles (footprint, ``vehicle_id``). The patrol route is not part of
the schema: it goes into ``route.json`` (``{"frame": "map", "closed": true, "start": {x, y, yaw},
"waypoints": [[x, y], ...]}`` in metres / radians).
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
from sim.lot import Lot


def groundtruth_collection(lot: Lot, proj: LocalProjection) -> dict[str, Any]:
    """The FeatureCollection of ``lot`` (map frame = local ENU at ``proj``'s origin)."""
    occupied = {v.spot_id for v in lot.vehicles if v.spot_id is not None}
    feats = [geojson.marking_feature(m.id, m.p0, m.p1, m.width, m.color, proj) for m in lot.markings]
    feats += [
        geojson.spot_feature(s.id, s.polygon, s.type, s.id in occupied, proj, entrance=s.entrance) for s in lot.spots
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
    """Write ``groundtruth.geojson`` and ``route.json`` into ``folder`` atomically; returns the GeoJSON path."""
    from sim.outputs import atomic_write_text

    folder = Path(folder)
    atomic_write_text(folder / "route.json", route_text(lot))
    return atomic_write_text(folder / "groundtruth.geojson", groundtruth_text(lot, proj))
