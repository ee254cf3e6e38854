"""The shared GeoJSON schema of ``map.geojson`` and ``groundtruth.geojson``, pure helpers
(docs/architecture.md, Outputs).

A ``FeatureCollection`` in WGS84 lon/lat (RFC 7946) with the foreign member ``"origin": {"lat", "lon"}``;
local metres (x east, y north) relate to lon/lat through :class:`mapping.geo.LocalProjection` centred
there. Every feature has a top-level ``id`` and ``properties.id`` (the same stable string) and
``properties.kind``:

* ``marking``: LineString along the paint's centre line; ``width_m``, ``color``;
* ``spot``: Polygon; ``type`` (perpendicular | angled | parallel | cluster2x2), ``occupied``;
  optional ``confidence`` (map output), ``entrance`` (LineString coordinates of the open side),
  ``history`` (one of empty | occupied | continuing per patrol);
* ``vehicle``: Polygon footprint; ``vehicle_id`` in ground truth;
* ``path``: LineString of the robot's trajectory.

Polygons are written as closed rings (first = last position) with the exterior counter-clockwise (the
right-hand rule of RFC 7946 §3.1.6). Coordinates are rounded to ``DECIMALS`` decimal degrees (~0.01 mm).
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mapping.geo import LocalProjection
from perception.geometry import ccw, signed_area

DECIMALS = 10
KINDS = ("marking", "spot", "vehicle", "path")
SPOT_TYPES = ("perpendicular", "angled", "parallel", "cluster2x2")
SPOT_STATES = ("empty", "occupied", "continuing")


def ccw_ring(xy) -> np.ndarray:
    """(N,2) ring → open (no repeated last point) counter-clockwise (N',2) ring."""
    a = np.asarray(xy, float).reshape(-1, 2)
    if len(a) > 1 and np.allclose(a[0], a[-1]):
        a = a[:-1]
    if len(a) < 3:
        raise ValueError(f"a polygon ring needs 3 distinct points, got {len(a)}")
    return ccw(a)


def _ll(proj: LocalProjection, xy) -> list[list[float]]:
    return [[round(float(lon), DECIMALS), round(float(lat), DECIMALS)] for lon, lat in proj.to_lonlat(xy)]


def _polygon(proj: LocalProjection, xy) -> dict[str, Any]:
    ring = ccw_ring(xy)
    coords = _ll(proj, ring)
    coords.append(list(coords[0]))
    return {"type": "Polygon", "coordinates": [coords]}


def _feature(fid: str, kind: str, geometry: dict[str, Any], props: dict[str, Any]) -> dict[str, Any]:
    return {
        "type": "Feature",
        "id": fid,
        "geometry": geometry,
        "properties": {"kind": kind, "id": fid, **props},
    }


def marking_feature(
    fid: str, p0, p1, width_m: float, color: str, proj: LocalProjection, **extra
) -> dict[str, Any]:
    """A marking: centre line p0 → p1 [m, local], width [m], colour name."""
    geom = {"type": "LineString", "coordinates": _ll(proj, np.array([p0, p1], float))}
    return _feature(fid, "marking", geom, {"width_m": float(width_m), "color": str(color), **extra})


def spot_feature(
    fid: str,
    polygon,
    spot_type: str,
    occupied: bool,
    proj: LocalProjection,
    entrance=None,
    confidence: float | None = None,
    history: list[str] | None = None,
    **extra,
) -> dict[str, Any]:
    """A spot: polygon (N,2) [m, local], type, occupancy; optional entrance (2,2), confidence, history."""
    if spot_type not in SPOT_TYPES:
        raise ValueError(f"spot {fid}: type {spot_type!r} is not one of {SPOT_TYPES}")
    props: dict[str, Any] = {"type": spot_type, "occupied": bool(occupied)}
    if entrance is not None:
        props["entrance"] = _ll(proj, np.asarray(entrance, float))
    if confidence is not None:
        props["confidence"] = float(confidence)
    if history is not None:
        bad = [h for h in history if h not in SPOT_STATES]
        if bad:
            raise ValueError(f"spot {fid}: history states {bad} not in {SPOT_STATES}")
        props["history"] = list(history)
    return _feature(fid, "spot", _polygon(proj, polygon), {**props, **extra})


def vehicle_feature(
    fid: str, polygon, proj: LocalProjection, vehicle_id: str | None = None, **extra
) -> dict[str, Any]:
    """A vehicle footprint polygon (N,2) [m, local]; ``vehicle_id`` = identity across patrols (GT)."""
    props = {} if vehicle_id is None else {"vehicle_id": str(vehicle_id)}
    return _feature(fid, "vehicle", _polygon(proj, polygon), {**props, **extra})


def path_feature(fid: str, xy, proj: LocalProjection, **extra) -> dict[str, Any]:
    """The robot's trajectory, (N,2) [m, local], N ≥ 2."""
    xy = np.asarray(xy, float).reshape(-1, 2)
    if len(xy) < 2:
        raise ValueError(f"path {fid}: a LineString needs 2 positions, got {len(xy)}")
    return _feature(fid, "path", {"type": "LineString", "coordinates": _ll(proj, xy)}, dict(extra))


def feature_collection(features: Iterable[dict[str, Any]], proj: LocalProjection) -> dict[str, Any]:
    """The FeatureCollection with the ``origin`` member of ``proj``."""
    return {
        "type": "FeatureCollection",
        "origin": {"lat": proj.lat0, "lon": proj.lon0},
        "features": list(features),
    }


def dumps(fc: dict[str, Any]) -> str:
    """Stable text form (same collection → same bytes)."""
    return json.dumps(fc, indent=1, ensure_ascii=False) + "\n"


# --------------------------------------------------------------------------------------------- reading
@dataclass(frozen=True, eq=False)
class LocalFeature:
    """A feature in local metres: ``geometry`` (N,2) [m] — LineString positions, or a polygon's exterior
    ring open (no repeated last point) and counter-clockwise; ``properties`` as in the file."""

    kind: str
    id: str
    geometry: np.ndarray
    properties: dict[str, Any]


def read_collection(source: str | Path | dict[str, Any]) -> tuple[LocalProjection, list[LocalFeature]]:
    """Parse a collection (dict, JSON text or a path) into its projection and local-metre features.

    Raises ValueError naming the feature (id or index) on schema violations (see :func:`problems`).
    """
    if isinstance(source, dict):
        fc = source
    else:
        text = (
            Path(source).read_text()
            if isinstance(source, Path) or not str(source).lstrip().startswith("{")
            else str(source)
        )
        fc = json.loads(text)
    errs = problems(fc)
    if errs:
        raise ValueError(errs[0])
    proj = LocalProjection(float(fc["origin"]["lat"]), float(fc["origin"]["lon"]))
    out = []
    for f in fc["features"]:
        g = f["geometry"]
        coords = g["coordinates"][0] if g["type"] == "Polygon" else g["coordinates"]
        xy = proj.to_local(np.asarray(coords, float))
        if g["type"] == "Polygon":
            xy = ccw_ring(xy)
        p = f["properties"]
        out.append(LocalFeature(p["kind"], str(p.get("id", f.get("id"))), xy, dict(p)))
    return proj, out


def problems(fc: dict[str, Any]) -> list[str]:
    """Schema and RFC 7946 violations of a collection, one line each (empty list = valid)."""
    errs: list[str] = []
    if fc.get("type") != "FeatureCollection":
        return ["not a FeatureCollection"]
    o = fc.get("origin")
    if not isinstance(o, dict) or not {"lat", "lon"} <= set(o):
        errs.append("missing origin {lat, lon}")
    elif not (-90 <= o["lat"] <= 90 and -180 <= o["lon"] <= 180):
        errs.append(f"origin {o} is not WGS84")
    want = {"marking": "LineString", "spot": "Polygon", "vehicle": "Polygon", "path": "LineString"}
    for i, f in enumerate(fc.get("features", [])):
        p = f.get("properties") or {}
        name = f"feature {p.get('id', f.get('id', i))!r}"
        kind = p.get("kind")
        if kind not in want:
            errs.append(f"{name}: unknown kind {kind!r}")
            continue
        g = f.get("geometry") or {}
        if g.get("type") != want[kind]:
            errs.append(f"{name}: {kind} must be a {want[kind]}, got {g.get('type')}")
            continue
        rings = g["coordinates"] if g["type"] == "Polygon" else [g["coordinates"]]
        for ring in rings:
            a = np.asarray(ring, float)
            if a.ndim != 2 or a.shape[1] < 2 or len(a) < 2:
                errs.append(f"{name}: bad coordinates")
                break
            if not (np.all(np.abs(a[:, 0]) <= 180) and np.all(np.abs(a[:, 1]) <= 90)):
                errs.append(f"{name}: coordinates are not lon/lat degrees")
        if g["type"] == "Polygon" and not any(e.startswith(name) for e in errs):
            ext = np.asarray(rings[0], float)
            if len(ext) < 4 or not np.array_equal(ext[0], ext[-1]):
                errs.append(f"{name}: polygon ring is not closed")
            elif signed_area(ext[:-1]) <= 0:
                errs.append(f"{name}: exterior ring is not counter-clockwise (right-hand rule)")
            for hole in rings[1:]:
                h = np.asarray(hole, float)
                if signed_area(h[:-1]) >= 0:
                    errs.append(f"{name}: interior ring is not clockwise")
        if kind == "marking" and not ("width_m" in p and "color" in p):
            errs.append(f"{name}: marking needs width_m and color")
        if kind == "spot" and (p.get("type") not in SPOT_TYPES or not isinstance(p.get("occupied"), bool)):
            errs.append(f"{name}: spot needs type in {SPOT_TYPES} and boolean occupied")
    return errs
