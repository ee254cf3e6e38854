"""groundtruth.geojson: valid RFC 7946 in the shared schema, origin round trip within 1 mm, occupancy."""

from __future__ import annotations

import json

import numpy as np
import pytest
from shapely.geometry import Point, Polygon

from mapping import geojson
from mapping.geo import LocalProjection
from perception.geometry import signed_area
from robot.config import ConfigError
from sim.world.groundtruth import (
    groundtruth_collection,
    groundtruth_text,
    read_route,
    route_text,
    write_groundtruth,
)
from sim.world.lot import LotConfig, generate_lot

PROJ = LocalProjection(43.4723, -80.5449)
LAYOUTS = ["perpendicular", "angled", "parallel", "cluster2x2", "mixed"]


def _lot(layout, seed=0, **kw):
    return generate_lot(LotConfig(layout=layout, rows=3, spots_per_row=4, **kw), np.random.default_rng(seed))


@pytest.mark.parametrize("layout", LAYOUTS)
def test_valid_rfc7946_and_schema(layout):
    fc = groundtruth_collection(_lot(layout), PROJ)
    assert geojson.problems(fc) == []
    assert fc["type"] == "FeatureCollection" and fc["origin"] == {"lat": 43.4723, "lon": -80.5449}
    kinds = {f["properties"]["kind"] for f in fc["features"]}
    assert kinds == {"marking", "spot", "vehicle"}
    for f in fc["features"]:
        p, g = f["properties"], f["geometry"]
        assert f["id"] == p["id"]
        if p["kind"] == "spot":
            assert set(p) == {"kind", "id", "type", "occupied", "entrance"}
            assert p["type"] in geojson.SPOT_TYPES
        elif p["kind"] == "vehicle":
            assert set(p) == {"kind", "id", "vehicle_id"}
        else:
            assert set(p) == {"kind", "id", "width_m", "color"} and g["type"] == "LineString"
        if g["type"] == "Polygon":
            ring = np.array(g["coordinates"][0])
            assert np.array_equal(ring[0], ring[-1])
            assert signed_area(ring[:-1]) > 0
        pts = np.array(g["coordinates"][0] if g["type"] == "Polygon" else g["coordinates"])
        # lon first: the origin is at lon −80.5, lat 43.5
        assert np.all(np.abs(pts[:, 0] + 80.5449) < 0.01) and np.all(np.abs(pts[:, 1] - 43.4723) < 0.01)


@pytest.mark.parametrize("layout", ["angled", "mixed"])
def test_origin_round_trip_within_1mm(layout):
    lot = _lot(layout, 2)
    proj, feats = geojson.read_collection(json.loads(groundtruth_text(lot, PROJ)))
    assert (proj.lat0, proj.lon0) == (PROJ.lat0, PROJ.lon0)
    by = {(f.kind, f.id): f for f in feats}
    for m in lot.markings:
        assert np.abs(by["marking", m.id].geometry - [m.p0, m.p1]).max() < 1e-3
    for s in lot.spots:
        g = by["spot", s.id]
        assert np.abs(g.geometry - s.polygon).max() < 1e-3  # lot polygons are CCW already
        ent = proj.to_local(np.array(g.properties["entrance"]))
        assert np.abs(ent - s.entrance).max() < 1e-3
    for v in lot.vehicles:
        assert np.abs(by["vehicle", v.id].geometry - v.footprint()).max() < 1e-3
    assert len(feats) == len(lot.markings) + len(lot.spots) + len(lot.vehicles)


@pytest.mark.parametrize("layout", LAYOUTS)
def test_occupied_spots_hold_exactly_one_vehicle(layout):
    lot = _lot(layout, 4, occupancy=0.6, over_line_prob=0.4)
    _, feats = geojson.read_collection(groundtruth_collection(lot, PROJ))
    spots = [f for f in feats if f.kind == "spot"]
    centres = [Polygon(f.geometry).centroid for f in feats if f.kind == "vehicle"]
    vehicles = [Polygon(f.geometry) for f in feats if f.kind == "vehicle"]
    assert any(s.properties["occupied"] for s in spots) and not all(s.properties["occupied"] for s in spots)
    for s in spots:
        poly = Polygon(s.geometry)
        inside = sum(poly.contains(c) for c in centres)
        assert inside == (1 if s.properties["occupied"] else 0), s.id
    for i in range(len(vehicles)):
        for j in range(i + 1, len(vehicles)):
            assert vehicles[i].intersection(vehicles[j]).area < 1e-9


def test_same_seed_identical_text_and_route_file(tmp_path):
    a = groundtruth_text(_lot("mixed", 7), PROJ)
    assert a == groundtruth_text(_lot("mixed", 7), PROJ) and a != groundtruth_text(_lot("mixed", 8), PROJ)
    lot = _lot("mixed", 7)
    path = write_groundtruth(tmp_path, lot, PROJ)
    assert path.read_text() == a and not list(tmp_path.glob(".*"))
    route = json.loads((tmp_path / "route.json").read_text())
    assert route["frame"] == "map" and route["closed"] is True
    wp = np.array(route["waypoints"])
    assert wp.shape == lot.route.shape and np.abs(wp - lot.route).max() < 1e-5
    assert route["start"]["x"] == pytest.approx(lot.start.x) and (
        tmp_path / "route.json"
    ).read_text() == route_text(lot)
    assert Point(wp[0]).distance(Point(route["start"]["x"], route["start"]["y"])) < 1e-5
    wp2, start = read_route(tmp_path / "route.json")
    assert np.array_equal(wp2, wp) and start.yaw == pytest.approx(lot.start.yaw, abs=1e-8)
    (tmp_path / "bad.json").write_text(
        '{"frame": "odom", "start": {"x": 0, "y": 0, "yaw": 0}, "waypoints": [[0, 0]]}'
    )
    with pytest.raises(ConfigError, match=r"bad\.json"):
        read_route(tmp_path / "bad.json")
