"""Lot generator: determinism, stall geometry per type, vehicles, structure, route, impossible lots."""

from __future__ import annotations

import math

import numpy as np
import pytest
from shapely.geometry import LineString, Point, Polygon

from robot.config import ConfigError, validate
from sim.world.lot import LotConfig, generate_lot
from sim.world.route import dubins_words, sample_dubins

LAYOUTS = ["perpendicular", "angled", "parallel", "cluster2x2", "mixed"]


def _lot(seed=0, **kw):
    base = dict(rows=3, spots_per_row=5)
    base.update(kw)
    return generate_lot(LotConfig(**base), np.random.default_rng(seed))


def _fingerprint(lot):
    return (
        [(s.id, s.polygon.tobytes()) for s in lot.spots],
        [(v.id, v.spot_id, v.center.tobytes(), v.yaw, v.size_class, v.plate) for v in lot.vehicles],
        [(m.id, m.p0.tobytes(), m.p1.tobytes()) for m in lot.markings],
        [(s.kind, s.id, s.footprint.tobytes()) for s in lot.statics],
        lot.route.tobytes(),
    )


@pytest.mark.parametrize("layout", LAYOUTS)
def test_same_seed_same_lot_different_seed_differs(layout):
    a, b, c = _lot(1, layout=layout), _lot(1, layout=layout), _lot(2, layout=layout)
    assert _fingerprint(a) == _fingerprint(b)
    assert [v.center.tobytes() for v in a.vehicles] != [v.center.tobytes() for v in c.vehicles]


def _edges(poly):
    return [poly[(i + 1) % 4] - poly[i] for i in range(4)]


def _angle_deg(u, v):
    c = abs(float(u @ v)) / (np.linalg.norm(u) * np.linalg.norm(v))
    return math.degrees(math.acos(min(1.0, c)))


def _is_ccw(poly):
    x, y = poly[:, 0], poly[:, 1]
    return float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)) > 0


@pytest.mark.parametrize("w,length", [(2.6, 5.5), (2.75, 5.8)])
def test_perpendicular_and_cluster_stalls(w, length):
    for layout in ("perpendicular", "cluster2x2"):
        lot = _lot(layout=layout, stall_width=w, stall_length=length, occupancy=0.0)
        for s in lot.spots:
            assert _is_ccw(s.polygon)
            e = _edges(s.polygon)
            sides = sorted(np.linalg.norm(x) for x in e)
            assert sides[0] == pytest.approx(w, abs=1e-3) and sides[1] == pytest.approx(w, abs=1e-3)
            assert sides[2] == pytest.approx(length, abs=1e-3) and sides[3] == pytest.approx(length, abs=1e-3)
            assert _angle_deg(e[0], e[1]) == pytest.approx(90.0, abs=0.1)
            ent = s.entrance[1] - s.entrance[0]
            assert np.linalg.norm(ent) == pytest.approx(w, abs=1e-3)


def test_cluster_gaps_make_2x2_clusters():
    lot = _lot(layout="cluster2x2", rows=2, spots_per_row=6, cluster_gap=1.5, occupancy=0.0)
    row0 = sorted((s for s in lot.spots if s.row == 0), key=lambda s: s.polygon[:, 0].min())
    xs = [s.polygon[:, 0].min() for s in row0]
    gaps = np.diff(xs) - 2.7
    assert np.allclose(gaps, [0.0, 1.5, 0.0, 1.5, 0.0], atol=1e-6)
    # rows 0 and 1 are back to back: the same columns share the back line
    row1 = sorted((s for s in lot.spots if s.row == 1), key=lambda s: s.polygon[:, 0].min())
    assert np.allclose([s.polygon[:, 0].min() for s in row1], xs)
    assert row0[0].polygon[:, 1].max() == pytest.approx(row1[0].polygon[:, 1].min())


@pytest.mark.parametrize("angle", [45.0, 60.0])
def test_angled_stalls(angle):
    w, length = 2.7, 6.5
    lot = _lot(layout="angled", angle_deg=angle, stall_width=w, angled_length=length, occupancy=0.0)
    for s in lot.spots:
        assert _is_ccw(s.polygon)
        ent = s.entrance[1] - s.entrance[0]
        # the separators are the polygon edges that are not parallel to the entrance
        seps = [e for e in _edges(s.polygon) if _angle_deg(e, ent) > 1.0]
        assert len(seps) == 2
        for sep in seps:
            assert np.linalg.norm(sep) == pytest.approx(length, abs=1e-3)
            assert _angle_deg(sep, ent) == pytest.approx(angle, abs=0.1)
        # stall width = distance between the two separator lines
        u = seps[0] / np.linalg.norm(seps[0])
        n = np.array([-u[1], u[0]])
        assert abs(float((s.entrance[1] - s.entrance[0]) @ n)) == pytest.approx(w, abs=1e-3)


def test_parallel_stalls():
    lot = _lot(layout="parallel", parallel_width=2.5, parallel_length=6.7, occupancy=0.0)
    for s in lot.spots:
        assert _is_ccw(s.polygon)
        ent = s.entrance[1] - s.entrance[0]
        assert np.linalg.norm(ent) == pytest.approx(6.7, abs=1e-3)
        sides = sorted(np.linalg.norm(e) for e in _edges(s.polygon))
        assert sides[:2] == pytest.approx([2.5, 2.5], abs=1e-3)
        assert abs(ent[1]) < 1e-9  # along the aisle


def test_markings_options():
    lot = _lot(layout="perpendicular", rows=2, spots_per_row=4, line_width=0.15, line_color="yellow")
    sep = [m for m in lot.markings if "-sep" in m.id]
    assert len(sep) == 2 * 5 and all(m.width == 0.15 and m.color == "yellow" for m in lot.markings)
    assert any(m.id.endswith("-back") for m in lot.markings)
    no_end = _lot(layout="perpendicular", rows=2, spots_per_row=4, end_lines=False, back_lines=False)
    ids = {m.id for m in no_end.markings}
    assert (
        len(ids) == 2 * 3
        and "A-sep00" not in ids
        and "A-sep04" not in ids
        and not any(i.endswith("back") for i in ids)
    )
    dbl = _lot(layout="perpendicular", rows=1, spots_per_row=4, double_lines=True, double_line_gap=0.4)
    by = {m.id: m for m in dbl.markings}
    assert abs(by["A-sep02b"].p0[0] - by["A-sep02"].p0[0]) == pytest.approx(0.4)
    assert (by["A-sep02b"].p0[0] + by["A-sep02"].p0[0]) / 2 == pytest.approx(dbl.spots[1].polygon[:, 0].max())
    assert len({m.id for m in dbl.markings}) == len(dbl.markings)


@pytest.mark.parametrize("layout", LAYOUTS)
def test_vehicles_inside_one_per_spot_no_overlap(layout):
    for seed in (0, 1):
        lot = _lot(seed, layout=layout, occupancy=0.9, over_line_prob=0.3)
        spots = {s.id: Polygon(s.polygon) for s in lot.spots}
        polys = [Polygon(v.footprint()) for v in lot.vehicles]
        for i in range(len(polys)):
            for j in range(i + 1, len(polys)):
                assert polys[i].intersection(polys[j]).area == 0.0, (lot.vehicles[i].id, lot.vehicles[j].id)
        per_spot = {}
        for v in lot.vehicles:
            per_spot.setdefault(v.spot_id, []).append(v)
            assert spots[v.spot_id].contains(Point(v.center))
            assert v.size_class in ("compact", "sedan", "suv", "van", "pickup") and len(v.plate) == 8
        assert all(len(vs) == 1 for vs in per_spot.values())
        for s in lot.statics:
            if s.kind in ("curb", "island", "pole"):
                assert all(Polygon(s.footprint).intersection(p).area == 0.0 for p in polys)


def test_some_vehicles_cross_a_line_and_sizes_vary():
    lot = _lot(3, rows=4, spots_per_row=8, occupancy=1.0, over_line_prob=0.5)
    lines = [LineString([m.p0, m.p1]).buffer(m.width / 2) for m in lot.markings if "-sep" in m.id]
    crossing = [v for v in lot.vehicles if any(Polygon(v.footprint()).intersects(b) for b in lines)]
    assert 0 < len(crossing) < len(lot.vehicles)
    assert len({v.size_class for v in lot.vehicles}) >= 3
    calm = _lot(
        3,
        rows=4,
        spots_per_row=8,
        occupancy=1.0,
        over_line_prob=0.0,
        position_noise=0.0,
        heading_noise_deg=0.0,
    )
    assert not any(any(Polygon(v.footprint()).intersects(b) for b in lines) for v in calm.vehicles)


def test_occupancy_rate_and_explicit_list():
    assert len(_lot(layout="perpendicular", occupancy=0.0).vehicles) == 0
    assert len(_lot(layout="perpendicular", occupancy=1.0).vehicles) == 15
    lot = _lot(layout="perpendicular", occupied=("A01", "B03", "C05"))
    assert sorted(v.spot_id for v in lot.vehicles) == ["A01", "B03", "C05"]


def test_structure_names_and_options():
    lot = _lot(layout="mixed", rows=4, trees=True, buildings=3)
    kinds = {s.kind for s in lot.statics}
    assert kinds == {"curb", "island", "pole", "building", "fence", "tree"}
    assert len({(s.kind, s.id) for s in lot.statics}) == len(lot.statics)
    bare = _lot(curbs=False, islands=False, lamp_posts=False, buildings=0, fences=False, trees=False)
    assert bare.statics == ()


def test_mixed_lot_has_all_types():
    lot = _lot(layout="mixed", rows=7, spots_per_row=12)
    assert {s.type for s in lot.spots} == {"perpendicular", "angled", "parallel", "cluster2x2"}
    assert 40 <= len(lot.spots) <= 80
    assert len({s.id for s in lot.spots}) == len(lot.spots)


@pytest.mark.parametrize(
    "data,needle",
    [
        ({"rows": 0}, "zero spots"),
        ({"spots_per_row": 0}, "zero spots"),
        ({"layout": "hexagonal"}, "layout"),
        ({"stall_width": 30.0, "length": 25.0}, "larger than the lot"),
        ({"spots_per_row": 20, "length": 40.0}, "long"),
        ({"rows": 6, "width": 20.0}, "wide"),
        ({"occupied": ["Z42"]}, "unknown spot"),
        ({"row_types": ["parallel"]}, "mixed"),
    ],
)
def test_impossible_lots_are_one_line_config_errors(data, needle):
    with pytest.raises(ConfigError) as err:
        validate(LotConfig, data, "lot.toml")
    msg = str(err.value)
    assert "\n" not in msg and needle in msg and msg.startswith("lot.toml")


def test_generate_lot_rejects_unvalidated_params():
    with pytest.raises(ConfigError, match="zero spots"):
        generate_lot(
            LotConfig.model_construct(**{**LotConfig().model_dump(), "rows": 0}), np.random.default_rng(0)
        )


# --------------------------------------------------------------------------------------------- route
def _circumradii(xy):
    a, b, c = xy[:-2], xy[1:-1], xy[2:]
    ab, bc, ca = (np.linalg.norm(b - a, axis=1), np.linalg.norm(c - b, axis=1), np.linalg.norm(a - c, axis=1))
    cross = np.abs((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0])
    with np.errstate(divide="ignore"):
        return np.where(cross > 1e-9, ab * bc * ca / (2 * cross), np.inf)


@pytest.mark.parametrize("layout", LAYOUTS)
def test_route_passes_every_entrance_with_feasible_turns(layout):
    for rows in (1, 2, 3):
        lot = _lot(4, layout=layout, rows=rows, spots_per_row=4, occupancy=0.8)
        route = LineString(lot.route)
        for s in lot.spots:
            d = route.distance(Point(s.entrance.mean(axis=0)))
            assert 1.5 <= d <= 2.5, (s.id, d)
        assert np.allclose(lot.route[0], lot.route[-1], atol=1e-6)  # closed loop
        assert np.allclose(lot.route[0], [lot.start.x, lot.start.y])
        step = lot.route[1] - lot.route[0]
        assert math.atan2(step[1], step[0]) == pytest.approx(lot.start.yaw, abs=1e-6)
        assert np.max(np.linalg.norm(np.diff(lot.route, axis=0), axis=1)) <= lot.params.route_spacing + 1e-9
        assert _circumradii(lot.route).min() >= 0.95 * lot.params.route_turn_radius
        for v in lot.vehicles:
            assert route.distance(Polygon(v.footprint())) >= lot.params.route_clearance - 1e-6
        for st in lot.statics:
            assert route.distance(Polygon(st.footprint)) >= lot.params.route_clearance - 1e-6
        x0, y0, x1, y1 = lot.bounds
        assert lot.route[:, 0].min() > x0 and lot.route[:, 0].max() < x1
        assert lot.route[:, 1].min() > y0 and lot.route[:, 1].max() < y1


def test_dubins_words_end_at_the_goal():
    rng = np.random.default_rng(5)
    seen = set()
    for _ in range(300):
        q0 = tuple(rng.uniform([-5, -5, -np.pi], [5, 5, np.pi]))
        q1 = tuple(rng.uniform([-5, -5, -np.pi], [5, 5, np.pi]))
        for word, lengths in dubins_words(q0, q1, 2.0):
            seen.add(word)
            end = sample_dubins(q0, word, lengths, 2.0, 0.1)[-1]
            assert np.allclose(end[:2], q1[:2], atol=1e-6)
            assert math.remainder(end[2] - q1[2], 2 * math.pi) == pytest.approx(0.0, abs=1e-6)
    assert seen == {"LSL", "RSR", "LSR", "RSL", "RLR", "LRL"}


def test_too_narrow_cross_aisles_fail_with_a_route_error():
    with pytest.raises(ConfigError, match="route"):
        _lot(layout="perpendicular", rows=2, end_aisle_width=3.0, islands=False, route_turn_radius=6.0)


# --------------------------------------------------------------------------------------------- random lots
def _random(seed):
    return generate_lot(LotConfig(layout="random"), np.random.default_rng(seed))


def test_random_layout_same_seed_same_lot():
    a, b, c = _random(5), _random(5), _random(6)
    assert _fingerprint(a) == _fingerprint(b)
    assert a.params == b.params and a.params != c.params
    assert a.params.layout != "random"  # the lot carries the drawn parameters


def test_random_layout_draws_from_wide_ranges():
    from sim.world.lot import sample_lot_params

    lots = [_random(s) for s in range(60)]
    types = {s.type for lot in lots for s in lot.spots}
    assert types == {"perpendicular", "angled", "parallel", "cluster2x2"}
    ps = [lot.params for lot in lots]
    angles = [p.angle_deg for p in ps]
    assert 30.0 <= min(angles) < 36.0 and 74.0 < max(angles) <= 80.0
    assert {p.line_color for p in ps} == {"white", "yellow"}
    assert any(p.double_lines for p in ps) and not all(p.double_lines for p in ps)
    assert any(not p.end_lines for p in ps) and any(not p.back_lines for p in ps)
    assert any(p.islands for p in ps) and any(not p.curbs for p in ps)
    assert any(p.row_colors and len(set(p.row_colors)) == 2 for p in ps)
    assert min(p.occupancy for p in ps) < 0.3 and max(p.occupancy for p in ps) > 0.8
    for lot in lots:
        p = lot.params
        assert p.end_lines or p.back_lines  # no end separators: the back line is there
        types = p.row_types or (p.layout,) * p.rows
        for k, t in enumerate(types):
            if t == "cluster2x2":  # cluster rows come in bands of two
                assert types[k ^ 1] == "cluster2x2"
        # every drawn lot is one the generator takes as given
        again = generate_lot(p, np.random.default_rng(0))
        assert len(again.spots) == len(lot.spots)
    # the base's route settings are kept
    base = LotConfig(layout="random", route_offset=2.5)
    assert sample_lot_params(base, np.random.default_rng(1)).route_offset == 2.5


def test_random_layout_rejects_what_it_draws_itself():
    with pytest.raises(ValueError, match="random"):
        LotConfig(layout="random", row_types=("perpendicular",))


def test_row_spots_and_row_colours():
    lot = _lot(
        layout="mixed",
        rows=3,
        row_types=("perpendicular", "angled", "parallel"),
        row_spots=(4, 3, 2),
        row_colors=("yellow", "white"),
        occupancy=0.0,
    )
    per_row = [sum(s.row == r for s in lot.spots) for r in range(3)]
    assert per_row == [4, 3, 2]
    colours = {m.id[0]: m.color for m in lot.markings if "-sep" in m.id}
    assert colours == {"A": "yellow", "B": "white", "C": "yellow"}
    assert next(m.color for m in lot.markings if m.id == "AB-back") == "yellow"
