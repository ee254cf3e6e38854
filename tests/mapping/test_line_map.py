import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mapping.line_map import LineMap, LineMapConfig
from perception.geometry import Pose2
from perception.types import LineSegment

FAST = settings(max_examples=25, deadline=None, derandomize=True)

# well separated true lines: (p0, p1)
TRUE_LINES = [
    ((0.0, 0.0), (6.0, 0.0)),
    ((0.0, 2.7), (6.0, 2.7)),
    ((0.0, -1.0), (0.0, -6.5)),
    ((3.0, -2.0), (7.0, -6.0)),
    ((10.0, 0.0), (10.0, 5.5)),
]


def _fragments(rng: np.random.Generator, per_line: int = 6) -> list[LineSegment]:
    """Noisy overlapping observations of TRUE_LINES, in map frame, chained so they cover each line."""
    out = []
    for p0, p1 in TRUE_LINES:
        a, b = np.array(p0), np.array(p1)
        d = b - a
        n = np.array([-d[1], d[0]]) / np.linalg.norm(d)
        for k in range(per_line):
            t0 = max(0.0, k / per_line - 0.08)
            t1 = min(1.0, (k + 1) / per_line + 0.08)
            q0 = a + t0 * d + n * rng.normal(0, 0.01)
            q1 = a + t1 * d + n * rng.normal(0, 0.01)
            if rng.random() < 0.5:
                q0, q1 = q1, q0
            out.append(
                LineSegment(
                    tuple(q0),
                    tuple(q1),
                    width=0.1 + rng.normal(0, 0.005),
                    support=int(rng.integers(1, 4)),
                    frame="map",
                )
            )
    return out


def _match(a: list[LineSegment], b: list[LineSegment], tol: float) -> bool:
    if len(a) != len(b):
        return False
    used = set()
    for s in a:
        best, bi = np.inf, -1
        for j, t in enumerate(b):
            e1 = max(np.hypot(*np.subtract(s.p0, t.p0)), np.hypot(*np.subtract(s.p1, t.p1)))
            e2 = max(np.hypot(*np.subtract(s.p0, t.p1)), np.hypot(*np.subtract(s.p1, t.p0)))
            if min(e1, e2) < best and j not in used:
                best, bi = min(e1, e2), j
        if best > tol:
            return False
        used.add(bi)
    return True


@FAST
@given(seed=st.integers(0, 2**31 - 1), perm_seed=st.integers(0, 2**31 - 1))
def test_update_is_order_insensitive(seed, perm_seed):
    frags = _fragments(np.random.default_rng(seed))
    order = np.random.default_rng(perm_seed).permutation(len(frags))
    m1, m2 = LineMap(), LineMap()
    m1.update(frags, Pose2())
    m2.update([frags[i] for i in order], Pose2())
    s1, s2 = m1.segments(), m2.segments()
    assert len(s1) == len(TRUE_LINES)
    assert _match(s1, s2, tol=0.02)
    assert sum(s.support for s in s1) == sum(f.support for f in frags) == sum(s.support for s in s2)
    # and the map is the truth within noise
    truth = [LineSegment(p0, p1, frame="map") for p0, p1 in TRUE_LINES]
    assert _match(s1, truth, tol=0.06)


@FAST
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 120))
def test_index_queries_equal_brute_force(seed, n):
    rng = np.random.default_rng(seed)
    m = LineMap()
    for _ in range(n):
        p0 = rng.uniform(-30, 30, 2)
        p1 = p0 + rng.normal(0, 3, 2)
        m.update([LineSegment(tuple(p0), tuple(p1), frame="map")], Pose2())
    for _ in range(20):
        c = rng.uniform(-35, 35, 2)
        h = rng.uniform(0.1, 15, 2)
        box = (c[0] - h[0], c[1] - h[1], c[0] + h[0], c[1] + h[1])
        assert m.query(box) == m.query_brute_force(box)
    # every indexed box holds its segment
    for i, s in m.items():
        b = m._bbox[i]
        for p in (s.p0, s.p1):
            assert b[0] <= p[0] <= b[2] and b[1] <= p[1] <= b[3]


def test_serialisation_round_trip_is_exact_and_keeps_working():
    frags = _fragments(np.random.default_rng(3))
    m = LineMap(LineMapConfig(angle_gate_deg=5.0))
    m.update(frags[:20], Pose2())
    m2 = LineMap.from_dict(json.loads(json.dumps(m.to_dict())))
    assert m2.config == m.config
    assert m2.items() == m.items()
    ids1 = m.update(frags[20:], Pose2())
    ids2 = m2.update(frags[20:], Pose2())
    assert ids1 == ids2 and m2.items() == m.items()
    box = (-100.0, -100.0, 100.0, 100.0)
    assert m2.query(box) == m.query(box)


def test_support_weighted_merge_and_pose_transform():
    m = LineMap()
    pose = Pose2(5.0, -2.0, np.pi / 2)
    # in base_link, two observations of the line y=0 at offsets 0.0 (support 3) and 0.08 (support 1)
    ids = m.update(
        [
            LineSegment((0.0, 0.0), (4.0, 0.0), width=0.10, support=3),
            LineSegment((1.0, 0.08), (6.0, 0.08), width=0.14, support=1),
        ],
        pose,
    )
    assert ids == [ids[0], ids[0]]
    (s,) = m.segments()
    assert s.support == 4 and s.frame == "map"
    assert s.width == pytest.approx(0.11)
    # base x -> map +y, base y -> map -x: offset 0.02 base y -> map x = 5 - 0.02
    xs = [s.p0[0], s.p1[0]]
    assert xs == pytest.approx([4.98, 4.98], abs=1e-3)
    ys = sorted([s.p0[1], s.p1[1]])
    assert ys == pytest.approx([-2.0, 4.0], abs=2e-3)  # extent = union of projections


def test_gates_keep_distinct_lines_apart():
    m = LineMap(LineMapConfig(angle_gate_deg=6.0, offset_gate=0.15, gap_gate=0.5))
    base = LineSegment((0, 0), (5, 0), frame="map")
    ids = m.update(
        [
            base,
            LineSegment((0, 0.35), (5, 0.35), frame="map"),  # double line 0.35 m away: separate
            LineSegment((2.5, -2), (2.5, 2), frame="map"),  # perpendicular: separate
            LineSegment((5.9, 0), (8, 0), frame="map"),  # collinear, gap 0.9 > gate: separate
            LineSegment((0, 0), (5, 0.9), frame="map"),
        ],
        Pose2(),
    )  # 10 deg: separate
    assert len(set(ids)) == 5 and len(m) == 5
    # a bridging observation joins the gap; the ids of both pieces now name one segment
    (j,) = m.update([LineSegment((4.8, 0.01), (6.2, 0.01), frame="map")], Pose2())
    assert j == ids[0] and len(m) == 4
    s = dict(m.items())[j]
    assert sorted([s.p0[0], s.p1[0]]) == pytest.approx([0.0, 8.0], abs=0.01)


def test_returned_ids_point_at_surviving_segments():
    m = LineMap()
    ids = m.update(
        [
            LineSegment((0, 0), (2, 0), frame="map"),
            LineSegment((4, 0), (6, 0), frame="map"),
            LineSegment((1.5, 0), (4.5, 0), frame="map"),
        ],
        Pose2(),
    )
    assert ids == [0, 0, 0] and [i for i, _ in m.items()] == [0]


def test_bad_frame_and_degenerate_input():
    m = LineMap()
    with pytest.raises(ValueError):
        m.update([LineSegment((0, 0), (1, 0), frame="camera_front")], Pose2())
    assert m.update([LineSegment((1, 1), (1, 1))], Pose2()) == [-1]
    assert len(m) == 0
    with pytest.raises(ValueError):
        LineMapConfig(angle_gate_deg=0.0)


# ------------------------------------------------------------------ bridging gaps hidden by vehicles
def _car(cx: float, cy: float, length: float = 1.85, width: float = 4.6) -> np.ndarray:
    """Axis-aligned footprint corners (a car parked perpendicular to a back line along x)."""
    return np.array(
        [
            [cx - length / 2, cy - width / 2],
            [cx + length / 2, cy - width / 2],
            [cx + length / 2, cy + width / 2],
            [cx - length / 2, cy + width / 2],
        ]
    )


def _seg(x0, x1, y=0.0, y1=None, support=10):
    return LineSegment((x0, y), (x1, y if y1 is None else y1), width=0.12, support=support, frame="map")


def test_bridge_joins_pieces_across_a_gap_a_vehicle_hides():
    from mapping.line_map import bridge_hidden_gaps

    pieces = [_seg(0.0, 5.0, support=30), _seg(9.0, 14.0, y=0.02, support=10), _seg(0.0, 0.0, 3.0, 8.0)]
    cars = [_car(7.0, 2.6)]  # its rear end 0.3 m from the line, across the whole gap
    out = bridge_hidden_gaps(pieces, cars)
    assert len(out) == 2 and out[1] == pieces[2]  # the separator is untouched
    j = out[0]
    assert sorted([j.p0[0], j.p1[0]]) == pytest.approx([0.0, 14.0], abs=0.02)
    assert abs(j.p0[1]) < 0.02 and abs(j.p1[1]) < 0.02 and j.support == 40
    # no vehicle beside the gap (an aisle, or a line that really ends): kept apart
    assert bridge_hidden_gaps(pieces, []) == pieces
    assert bridge_hidden_gaps(pieces, [_car(30.0, 2.6)]) == pieces


def test_bridge_gates_offset_angle_gap_and_chains():
    from mapping.line_map import BridgeConfig, bridge_hidden_gaps

    cars = [_car(7.0, 2.6), _car(16.0, 2.6)]
    a = _seg(0.0, 5.0)
    assert len(bridge_hidden_gaps([a, _seg(9.0, 14.0, y=0.35)], cars)) == 2  # the other line of a double pair
    assert (
        len(bridge_hidden_gaps([a, _seg(9.0, 14.0, y=0.0, y1=0.45)], cars)) == 2
    )  # 5° apart: its far end 0.45 m off
    assert len(bridge_hidden_gaps([a, _seg(9.0, 14.0, y=0.6, y1=0.6)], cars)) == 2  # parallel, 0.6 m aside
    assert (
        len(bridge_hidden_gaps([a, _seg(9.0, 10.2, y=0.0, y1=0.05)], cars)) == 1
    )  # a short piece 2.4° off: joins
    assert len(bridge_hidden_gaps([a, _seg(9.0, 14.0)], cars, BridgeConfig(max_gap=3.5))) == 2  # gap too long
    chain = bridge_hidden_gaps([_seg(9.0, 14.0), _seg(18.0, 22.0), a], cars)  # one line seen in three pieces
    assert len(chain) == 1 and sorted([chain[0].p0[0], chain[0].p1[0]]) == pytest.approx(
        [0.0, 22.0], abs=0.02
    )


def test_bridge_joins_a_short_end_piece_without_turning_the_line():
    """A separator seen in front of a car and, beyond it, only its last 0.6 m at the back line: the piece
    joins it across the car, lengthening it to the back line without turning it (a crumb's own
    direction, 5° off here, and its high support do not count). Two crumbs do not join each other."""
    from mapping.line_map import bridge_hidden_gaps

    cars = [_car(7.0, 2.6)]
    a = _seg(0.0, 5.0, support=30)
    crumb = _seg(9.0, 9.6, y=0.01, y1=-0.04, support=200)
    (j,) = bridge_hidden_gaps([a, crumb], cars)
    assert sorted([j.p0[0], j.p1[0]]) == pytest.approx([0.0, 9.6], abs=0.02)
    assert abs(j.p0[1]) < 0.01 and abs(j.p1[1]) < 0.01
    crumbs = [_seg(4.4, 5.0), _seg(9.0, 9.6)]
    assert bridge_hidden_gaps(crumbs, cars) == crumbs


def test_an_end_a_car_hides_is_carried_on_to_the_line_it_runs_into():
    """A separator whose last 0.9 m, at the back line, a parked car hides: its end is carried on to the
    back line. Without a car beside the gap, or farther than end_reach short of it, or a short piece,
    the end stays."""
    from mapping.line_map import extend_hidden_ends

    back = _seg(0.0, 14.0, y=5.5)
    sep = _seg(2.7, 2.7, y=0.0, y1=4.6)
    far = _seg(8.1, 8.1, y=0.0, y1=3.5)  # 2 m short
    crumb = _seg(10.8, 10.8, y=2.6, y1=4.6)  # 2 m long: no stall line
    cars = [_car(3.9, 3.0), _car(9.3, 3.0), _car(12.0, 3.0)]
    out = extend_hidden_ends([back, sep, far, crumb], cars)
    assert out[1].p1 == pytest.approx((2.7, 5.5)) and out[1].p0 == sep.p0
    assert out[0] == back and out[2:] == [far, crumb]
    assert extend_hidden_ends([back, sep], [_car(30.0, 3.0)]) == [back, sep]


def test_drop_under_vehicles_keeps_lines_beside_and_across_a_car():
    from mapping.line_map import drop_under_vehicles

    car = _car(7.0, 2.6)  # x 6.075..7.925, y 0.3..4.9: long axis along y
    edge = _seg(6.25, 6.25, y=0.6, y1=4.6)  # along the car's side, just inside its footprint: the car itself
    beside = _seg(5.6, 5.6, y=0.3, y1=4.9)  # the separator 0.45 m beside it
    across = _seg(6.3, 7.7, y=2.0)  # across the car (not along its axis)
    back = _seg(0.0, 14.0)  # the back line the car's end nearly touches
    segs = [edge, beside, across, back]
    assert drop_under_vehicles(segs, [car]) == [beside, across, back]
    merged = _car(8.0, 2.6, length=4.0)  # 4 m wide: two cars fused into one box, covers nothing
    assert drop_under_vehicles(segs, [merged]) == segs
    assert drop_under_vehicles(segs, []) == segs


def test_line_ends_snap_to_the_line_they_run_into():
    from mapping.line_map import snap_ends

    back = LineSegment((0.0, 5.5), (13.0, 5.5), width=0.12, frame="map")
    over = LineSegment((2.7, 0.0), (2.7, 5.66), width=0.12, frame="map")  # 0.16 m past the centre line
    short = LineSegment((5.4, 0.0), (5.4, 5.42), width=0.12, frame="map")  # worn: stops 0.08 m short
    tip = (8.0 + 5.66 / np.tan(np.radians(55)), 5.66)
    angled = LineSegment((8.0, 0.0), tip, width=0.12, frame="map")
    free = LineSegment((10.0, 0.0), (10.0, 4.0), width=0.12, frame="map")  # ends 1.5 m before it: free
    out = snap_ends([back, over, short, angled, free])
    assert out[0] == back
    assert out[1].p1 == pytest.approx((2.7, 5.5)) and out[1].p0 == pytest.approx((2.7, 0.0))
    assert out[2].p1 == pytest.approx((5.4, 5.5))
    assert out[3].p1 == pytest.approx((8.0 + 5.5 / np.tan(np.radians(55)), 5.5))
    assert out[4] == free
    rev = snap_ends([back, over, short, angled, free][::-1])[::-1]
    assert [s.p0 + s.p1 for s in rev] == [s.p0 + s.p1 for s in out]  # the order does not matter


def test_an_end_run_on_along_a_line_leaving_the_junction_is_cut_back():
    """Herringbone rows: each separator meets the middle line where the other row's separator leaves it
    at 28°; the map ran one on by 0.9 m along the other's paint. It is cut back to the middle line. A
    separator that really runs on through the line (by a stall depth), and one run on with no line
    leaving the junction, are kept."""
    from mapping.line_map import trim_overshoots

    def seg(a, b):
        return LineSegment(tuple(map(float, a)), tuple(map(float, b)), width=0.12, frame="map")

    middle = seg((0.0, 5.0), (20.0, 5.0))
    lean = np.array([np.cos(np.radians(76.0)), np.sin(np.radians(76.0))])
    lower = seg(np.array([4.0, 5.0]) - 5.0 * lean, np.array([4.0, 5.0]) + 0.9 * lean)  # runs on 0.9 m
    upper = seg((4.0, 5.0), np.array([4.0, 5.0]) + 5.0 * np.array([-lean[0], lean[1]]))  # leaves at 28°
    through = seg((10.0, 0.0), (10.0, 10.0))  # a separator through both rows
    alone = seg((15.0, 0.0), (15.0, 5.9))  # runs on 0.9 m, nothing leaves its junction: kept
    out = trim_overshoots([middle, lower, upper, through, alone])
    assert out[1].p1 == pytest.approx((4.0, 5.0), abs=1e-9) and out[1].p0 == lower.p0
    assert out[0] == middle and out[2:] == [upper, through, alone]
    # the same with the leaving line itself run on through the junction: both are cut back
    upper_on = seg(np.array([4.0, 5.0]) - 0.7 * np.array([-lean[0], lean[1]]), upper.p1)
    out = trim_overshoots([middle, lower, upper_on])
    assert out[1].p1 == pytest.approx((4.0, 5.0), abs=1e-9)
    assert out[2].p0 == pytest.approx((4.0, 5.0), abs=1e-9) and out[2].p1 == upper_on.p1
    # a parallel tick run on 2.2 m along an angled separator leaving its edge-line junction at 20°
    edge = seg((0.0, 0.0), (20.0, 0.0))
    tick = seg((6.0, -2.4), (6.0, 2.2))
    leaving = seg(
        (6.0, 0.0),
        np.array([6.0, 0.0]) + 6.0 * np.array([-np.sin(np.radians(20.0)), np.cos(np.radians(20.0))]),
    )
    assert trim_overshoots([edge, tick, leaving])[1].p1 == pytest.approx((6.0, 0.0), abs=1e-9)


def test_short_pieces_along_longer_lines_are_dropped_and_ticks_kept():
    """The crumbs a junction's paint gives (short pieces lying along the lines that meet there) are
    pieces of those lines; a parallel tick leaving an edge line, a short line on its own, and the
    longer lines themselves are kept."""
    from mapping.line_map import CoveredConfig, drop_covered

    def seg(a, b):
        return LineSegment(tuple(map(float, a)), tuple(map(float, b)), width=0.12, frame="map")

    back = seg((0.0, 5.0), (12.0, 5.0))
    sep = seg((4.0, 0.0), (4.0, 5.0))
    crumbs = [seg((3.6, 5.1), (4.1, 4.2)), seg((4.05, 4.0), (4.1, 5.2)), seg((5.0, 4.9), (6.2, 5.15))]
    tick = seg((9.0, 5.0), (9.0, 3.2))  # 1.8 m, leaves the back line
    alone = seg((20.0, 0.0), (21.0, 0.0))
    segs = [back, sep, *crumbs, tick, alone]
    assert drop_covered(segs) == [back, sep, tick, alone]
    assert drop_covered(segs, CoveredConfig(max_length=0.0)) == segs
    with pytest.raises(ValueError, match="min_other"):
        CoveredConfig(max_length=3.0, min_other=2.5)


def test_map_ends_are_the_views_that_saw_them_not_the_outermost_one():
    """Twelve views of one line's end scatter 4 cm about it; views that cut the line short end well
    inside. The mapped end is the end, not the outermost view (about two sigma beyond it)."""
    rng = np.random.default_rng(2)
    m = LineMap()
    ends = []
    for _ in range(12):
        ends.append(5.0 + rng.normal(0.0, 0.04))
        m.update([LineSegment((0.0, 0.0), (ends[-1], 0.0), frame="map")], Pose2())
        m.update([LineSegment((0.0, 0.0), (rng.uniform(1.0, 4.0), 0.0), frame="map")], Pose2())
    (seg,) = m.segments()
    mapped = max(seg.p0[0], seg.p1[0])
    assert abs(mapped - 5.0) < 0.5 * abs(max(ends) - 5.0)
    back = LineMap.from_dict(m.to_dict()).segments()
    assert back[0].p0 == pytest.approx(seg.p0) and back[0].p1 == pytest.approx(seg.p1)


def test_map_ends_seen_by_their_views_are_their_median_without_the_outward_bias():
    """Sixty views of one line's end scatter 4 cm about it, sixty more cut the line short, and the far end
    of a worn piece short of the end is seen too. From the outermost views alone the end lies outwards by
    about their spread; from the views that saw bare ground beyond the paint (``seen``) it is their
    median, within 2 cm, and the worn piece's end does not pull it in. The seen endpoints survive
    serialisation."""
    rng = np.random.default_rng(5)
    plain, seen = LineMap(), LineMap()
    for _ in range(60):
        end = 5.0 + rng.normal(0.0, 0.04)
        cut = rng.uniform(1.0, 4.0)
        worn = 3.0 + rng.normal(0.0, 0.02)
        plain.update([LineSegment((0.0, 0.0), (end, 0.0), frame="map")], Pose2())
        plain.update([LineSegment((0.0, 0.0), (cut, 0.0), frame="map")], Pose2())
        seen.update([LineSegment((0.0, 0.0), (end, 0.0), frame="map", seen=(False, True))], Pose2())
        seen.update([LineSegment((0.0, 0.0), (cut, 0.0), frame="map")], Pose2())
        seen.update([LineSegment((0.0, 0.0), (worn, 0.0), frame="map", seen=(False, True))], Pose2())
    (a,) = plain.segments()
    (b,) = seen.segments()
    assert max(a.p0[0], a.p1[0]) - 5.0 > 0.03
    assert abs(max(b.p0[0], b.p1[0]) - 5.0) < 0.02
    assert min(b.p0[0], b.p1[0]) == pytest.approx(min(a.p0[0], a.p1[0]))  # no view saw the start
    back = LineMap.from_dict(json.loads(json.dumps(seen.to_dict())))
    assert back.items() == seen.items()


def test_the_blur_of_a_double_line_is_dropped_and_hatching_is_kept():
    from mapping.line_map import PairBlurConfig, drop_pair_blurs

    def seg(x0, y0, x1, y1):
        return LineSegment((x0, y0), (x1, y1), frame="map")

    pair = [seg(0.0, 0.0, 5.0, 0.0), seg(0.0, 0.4, 5.0, 0.4)]  # a double separator, 0.4 m apart
    blur = seg(0.2, 0.2, 4.8, 0.21)  # far frames saw the pair as one line half-way
    back = seg(-0.5, -1.0, -0.5, 2.0)  # the back line they meet
    assert drop_pair_blurs([*pair, blur, back]) == [*pair, back]
    # a line with a neighbour on one side only, or beside a pair over less than most of its length, stays
    assert drop_pair_blurs([pair[0], blur, back]) == [pair[0], blur, back]
    long_blur = seg(-6.0, 0.2, 5.0, 0.2)
    assert drop_pair_blurs([*pair, long_blur]) == [*pair, long_blur]
    # hatching: stripes 0.8 m apart, each inner stripe with one each side, farther than a pair's blur
    hatch = [seg(0.0, 0.8 * k, 4.0, 0.8 * k + 0.01) for k in range(5)]
    assert drop_pair_blurs(hatch) == hatch
    # two coincident copies of one line are no pair around a third
    assert drop_pair_blurs([pair[0], pair[0], blur]) == [pair[0], pair[0], blur]
    assert drop_pair_blurs([*pair, blur], PairBlurConfig(max_offset=0.0)) == [*pair, blur]
    with pytest.raises(ValueError, match="pair blur"):
        PairBlurConfig(cover=0.0)


def test_readout_configs_refuse_values_that_mean_nothing():
    from mapping.line_map import BridgeConfig, JunctionConfig

    for bad in (
        dict(overshoot=-1.0),
        dict(diverge_deg=(45.0, 10.0)),
        dict(diverge_deg=(0.0, 120.0)),
        dict(meet=float("nan")),
    ):
        with pytest.raises(ValueError, match="junction config"):
            JunctionConfig(**bad)
    for bad in (dict(end_reach=-0.5), dict(min_short=1.0), dict(end_min_length=float("nan"))):
        with pytest.raises(ValueError, match="hidden-gap config"):
            BridgeConfig(**bad)
    JunctionConfig(overshoot=0.0)  # 0: no end is cut back
    BridgeConfig(end_reach=0.0)  # 0: no end is carried on
