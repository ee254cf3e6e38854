"""Shared GeoJSON schema helpers: RFC 7946 rings, lon/lat order, origin member, local round trip."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mapping import geojson as gj
from mapping.geo import LocalProjection
from perception.geometry import signed_area

PROJ = LocalProjection(43.4723, -80.5449)
SQUARE_CW = np.array([[0.0, 0.0], [0.0, 2.0], [3.0, 2.0], [3.0, 0.0]])


def _sample_collection():
    feats = [
        gj.marking_feature("A-sep00", [1.0, 2.0], [1.0, 7.5], 0.12, "white", PROJ),
        gj.spot_feature("A01", SQUARE_CW, "perpendicular", True, PROJ, entrance=[[0, 0], [3, 0]]),
        gj.spot_feature(
            "A02", SQUARE_CW + [3, 0], "angled", False, PROJ, confidence=0.8, history=["empty", "occupied"]
        ),
        gj.vehicle_feature("V001", SQUARE_CW * 0.5, PROJ, vehicle_id="V001"),
        gj.path_feature("path", [[0, 0], [10, 0], [10, 5]], PROJ),
    ]
    return gj.feature_collection(feats, PROJ)


def test_ccw_ring_orients_and_opens():
    r = gj.ccw_ring(np.vstack([SQUARE_CW, SQUARE_CW[:1]]))
    assert len(r) == 4 and signed_area(r) == pytest.approx(6.0)
    assert np.array_equal(gj.ccw_ring(r), r)
    with pytest.raises(ValueError):
        gj.ccw_ring([[0, 0], [1, 1]])


def test_collection_is_valid_rfc7946_with_origin():
    fc = _sample_collection()
    assert gj.problems(fc) == []
    assert fc["origin"] == {"lat": 43.4723, "lon": -80.5449}
    for f in fc["features"]:
        assert f["id"] == f["properties"]["id"]
        g = f["geometry"]
        if g["type"] == "Polygon":
            ring = np.array(g["coordinates"][0])
            assert np.array_equal(ring[0], ring[-1]) and len(ring) == 5
            assert signed_area(ring[:-1]) > 0  # right-hand rule in lon/lat
        pts = np.array(g["coordinates"][0] if g["type"] == "Polygon" else g["coordinates"])
        assert np.all(np.abs(pts[:, 0] - -80.5449) < 0.01) and np.all(
            np.abs(pts[:, 1] - 43.4723) < 0.01
        )  # lon, lat
    spot = fc["features"][1]["properties"]
    assert spot["kind"] == "spot" and spot["type"] == "perpendicular" and spot["occupied"] is True
    assert len(spot["entrance"]) == 2
    m = fc["features"][0]["properties"]
    assert m == {"kind": "marking", "id": "A-sep00", "width_m": 0.12, "color": "white"}
    assert fc["features"][3]["properties"]["vehicle_id"] == "V001"


def test_read_back_in_local_metres_within_1mm(tmp_path):
    fc = _sample_collection()
    path = tmp_path / "m.geojson"
    path.write_text(gj.dumps(fc))
    for src in (fc, path, path.read_text()):
        proj, feats = gj.read_collection(src)
        assert (proj.lat0, proj.lon0) == (PROJ.lat0, PROJ.lon0)
        by = {f.id: f for f in feats}
        assert np.abs(by["A-sep00"].geometry - [[1.0, 2.0], [1.0, 7.5]]).max() < 1e-3
        ring = by["A01"].geometry
        assert signed_area(ring) > 0
        assert np.abs(np.sort(ring, axis=0) - np.sort(SQUARE_CW, axis=0)).max() < 1e-3
        assert by["A02"].properties["history"] == ["empty", "occupied"]
        assert by["path"].kind == "path" and by["path"].geometry.shape == (3, 2)


def test_dumps_is_stable():
    assert gj.dumps(_sample_collection()) == gj.dumps(_sample_collection())
    json.loads(gj.dumps(_sample_collection()))


def _broken(edit):
    fc = json.loads(gj.dumps(_sample_collection()))
    edit(fc)
    return gj.problems(fc)


def test_problems_are_named():
    def open_ring(fc):
        fc["features"][1]["geometry"]["coordinates"][0].pop()

    def clockwise(fc):
        fc["features"][1]["geometry"]["coordinates"][0].reverse()

    def latlon(fc):
        for pt in fc["features"][3]["geometry"]["coordinates"][0]:
            pt.reverse()  # lat, lon: the latitude slot then holds -80.5 (fine) ...
            pt[0], pt[1] = pt[0], pt[1] * 3  # ... and the "lat" leaves [-90, 90]

    def no_origin(fc):
        del fc["origin"]

    def unknown_kind(fc):
        fc["features"][0]["properties"]["kind"] = "puddle"

    def bad_type(fc):
        fc["features"][2]["properties"]["type"] = "diagonal"

    assert any("'A01'" in e and "not closed" in e for e in _broken(open_ring))
    assert any("'A01'" in e and "counter-clockwise" in e for e in _broken(clockwise))
    assert any("'V001'" in e and "lon/lat" in e for e in _broken(latlon))
    assert any("origin" in e for e in _broken(no_origin))
    assert any("'A-sep00'" in e and "unknown kind" in e for e in _broken(unknown_kind))
    assert any("'A02'" in e and "type" in e for e in _broken(bad_type))
    with pytest.raises(ValueError, match="origin"):
        fc = _sample_collection()
        del fc["origin"]
        gj.read_collection(fc)


def test_feature_builders_reject_bad_values():
    with pytest.raises(ValueError):
        gj.spot_feature("x", SQUARE_CW, "diagonal", False, PROJ)
    with pytest.raises(ValueError):
        gj.spot_feature("x", SQUARE_CW, "parallel", False, PROJ, history=["gone"])
    with pytest.raises(ValueError):
        gj.path_feature("p", [[0, 0]], PROJ)
