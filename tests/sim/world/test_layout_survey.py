"""sim.world.layout on what surveyors draw: no entrances (inferred from the aisle or route side, curbs
with their width), islands near a lane's end (the planner trims or goes round), and a gap too narrow
named in the error."""

from __future__ import annotations

import numpy as np
import pytest

from robot.config import ConfigError
from sim.world.lot import LotConfig
from tests.sim.world.test_layout import ORIGIN, _feat


def _row(prefix, x0, y_entrance, depth, n=5, width=2.7, facing=1.0, kind="perpendicular"):
    """Spots of one row (no entrance property) and their separators; ``facing`` +1: the entrance is the
    south side (the stalls reach north from it)."""
    f = []
    yb = y_entrance + facing * depth
    for k in range(n + 1):
        x = x0 + k * width
        f.append(
            _feat(
                "marking",
                f"{prefix}-sep{k}",
                "LineString",
                [[x, y_entrance], [x, yb]],
                width_m=0.1,
                color="white",
            )
        )
    for k in range(n):
        xa, xb = x0 + k * width, x0 + (k + 1) * width
        f.append(
            _feat(
                "spot",
                f"{prefix}{k + 1:02d}",
                "Polygon",
                [[xa, y_entrance], [xb, y_entrance], [xb, yb], [xa, yb]],
                type=kind,
                occupied=False,
            )
        )
    return f


def _collection(features):
    return {"type": "FeatureCollection", "origin": {"lat": ORIGIN[0], "lon": ORIGIN[1]}, "features": features}


def _lot(features, **params):
    from sim.world.layout import lot_from_geojson

    return lot_from_geojson(_collection(features), LotConfig(**params), np.random.default_rng(0))


def test_entrances_open_onto_the_aisle_when_curbs_are_drawn_at_the_stalls():
    """A row backed by a curb drawn 0.1 m behind it and a row of parallel stalls on the north curb, no
    entrance anywhere: the aisle sides are the entrances (the curbs' 0.2 m width closes the other side)."""
    f = _row("A", 8.0, 6.5, 5.5, facing=-1.0)  # entrance y = 6.5, back y = 1.0, curb at y = 0.9
    f.append(_feat("curb", "south", "LineString", [[0.0, 0.9], [40.0, 0.9]]))
    for k in range(3):  # parallel stalls 13.5–16.0, curb along their north side
        xa, xb = 8.0 + 6.7 * k, 8.0 + 6.7 * (k + 1)
        f.append(
            _feat(
                "spot",
                f"P{k + 1}",
                "Polygon",
                [[xa, 13.5], [xb, 13.5], [xb, 16.0], [xa, 16.0]],
                type="parallel",
            )
        )
    f.append(_feat("curb", "north", "LineString", [[0.0, 16.1], [40.0, 16.1]]))
    lot = _lot(f)
    for s in lot.spots:
        y = float(s.entrance[:, 1].mean())
        assert y == pytest.approx(6.5 if s.id.startswith("A") else 13.5), s.id


def test_a_row_open_on_both_sides_faces_the_drawn_route():
    f = _row("A", 8.0, 10.0, 5.5, facing=1.0)  # free paved space both north and south
    route = [[3.0, 7.5], [30.0, 7.5], [30.0, 22.0], [3.0, 22.0]]
    f.append(_feat("route", "patrol", "LineString", route))
    f.append(_feat("lot", "paved", "Polygon", [[0.0, 0.0], [35.0, 0.0], [35.0, 26.0], [0.0, 26.0]]))
    lot = _lot(f)
    assert all(float(s.entrance[:, 1].mean()) == pytest.approx(10.0) for s in lot.spots)
    # the route nearer the north side: the row faces north
    north = [[3.0, 18.0], [30.0, 18.0], [30.0, 24.0], [3.0, 24.0]]
    f[-2] = _feat("route", "patrol", "LineString", north)
    assert all(float(s.entrance[:, 1].mean()) == pytest.approx(15.5) for s in _lot(f).spots)
    # neither a route nor anything else to tell: the error says so
    with pytest.raises(ConfigError, match="both sides open onto aisles"):
        _lot(f[:-2] + f[-1:])


def test_the_planner_finds_its_way_past_an_island_by_a_lane_end():
    """Two rows facing each other across a 7 m aisle, and the island at row B's east end reaching 0.5 m
    beyond the end of its lane (which runs 1 m past the last entrance) and 0.7 m from it: the lane is
    driven short of it, and no route needs drawing."""
    f = _row("A", 8.0, 5.5, 5.5, facing=-1.0) + _row("B", 8.0, 12.5, 5.5, facing=1.0)
    x0 = 8.0 + 5 * 2.7 + 0.6
    f.append(_feat("island", "east", "Polygon", [[x0, 11.2], [x0 + 1.2, 11.2], [x0 + 1.2, 18.0], [x0, 18.0]]))
    f.append(_feat("lot", "paved", "Polygon", [[0.0, -0.5], [40.0, -0.5], [40.0, 22.0], [0.0, 22.0]]))
    lot = _lot(f)
    from shapely.geometry import LineString, Point, Polygon

    route = LineString(lot.route)
    island = next(s for s in lot.statics if s.kind == "island")
    assert route.distance(Polygon(island.footprint)) >= LotConfig().route_clearance - 1e-3
    for s in lot.spots:
        assert route.distance(Point(s.entrance.mean(axis=0))) <= LotConfig().route_offset + 0.3, s.id


def test_a_gap_too_narrow_for_the_turn_is_named():
    """An island closing the aisle's east end but for a 1.5 m gap to the paved edge: no turn fits, and
    the error says between what and how wide."""
    f = _row("A", 8.0, 5.5, 5.5, facing=-1.0) + _row("B", 8.0, 12.5, 5.5, facing=1.0)
    f.append(_feat("island", "wall", "Polygon", [[25.0, -0.5], [26.0, -0.5], [26.0, 20.5], [25.0, 20.5]]))
    f.append(_feat("lot", "paved", "Polygon", [[0.0, -0.5], [27.5, -0.5], [27.5, 22.0], [0.0, 22.0]]))
    with pytest.raises(
        ConfigError, match=r"gap near it is 1\.50 m, between island 'wall' and the paved edge"
    ):
        _lot(f)
