"""Spot detection on synthetic line maps of every layout type (built here, independent of
sim/world/lot.py)."""

import numpy as np
import pytest
from shapely.geometry import Polygon

from mapping.spots import SpotConfig, detect_spots
from perception.types import LineSegment


def _frame(origin, heading):
    o = np.asarray(origin, float)
    u = np.array([np.cos(heading), np.sin(heading)])  # along the aisle
    v = np.array([-u[1], u[0]])  # into the stalls
    return o, u, v


def perpendicular_row(origin, heading, n, width=2.7, depth=5.5, end_line=True, double=0.0):
    o, u, v = _frame(origin, heading)
    lines, spots = [], []
    for k in range(n + 1):
        a = o + k * width * u
        if double:
            for s in (-0.5 * double, 0.5 * double):
                lines.append((a + s * u, a + s * u + depth * v))
        else:
            lines.append((a, a + depth * v))
    if end_line:
        lines.append((o + depth * v, o + n * width * u + depth * v))
    for k in range(n):
        a = o + k * width * u
        spots.append(
            ("perpendicular", np.array([a, a + width * u, a + width * u + depth * v, a + depth * v]))
        )
    return lines, spots


def double_row(origin, heading, n, width=2.6, depth=5.4, middle_line=True):
    """Back-to-back rows: continuous separators of 2*depth, crossed by the shared middle line."""
    o, u, v = _frame(origin, heading)
    lines = [(o + k * width * u, o + k * width * u + 2 * depth * v) for k in range(n + 1)]
    if middle_line:
        lines.append((o + depth * v, o + n * width * u + depth * v))
    spots = []
    for k in range(n):
        a = o + k * width * u
        for b in (a, a + depth * v):
            spots.append(
                ("perpendicular", np.array([b, b + width * u, b + width * u + depth * v, b + depth * v]))
            )
    return lines, spots


def angled_row(origin, heading, n, theta_deg, width=2.7, length=5.5, end_line=True):
    o, u, v = _frame(origin, heading)
    th = np.radians(theta_deg)
    w = np.cos(th) * u + np.sin(th) * v  # stall direction, theta to the aisle
    pitch = width / np.sin(th)  # spacing along the aisle
    lines = [(o + k * pitch * u, o + k * pitch * u + length * w) for k in range(n + 1)]
    if end_line:
        lines.append((o + length * w, o + n * pitch * u + length * w))
    spots = []
    for k in range(n):
        a = o + k * pitch * u
        spots.append(("angled", np.array([a, a + pitch * u, a + pitch * u + length * w, a + length * w])))
    return lines, spots


def parallel_row(origin, heading, n, length=6.7, depth=2.5):
    """An edge line along the curb and ticks of ``depth`` perpendicular to it every ``length``."""
    o, u, v = _frame(origin, heading)
    lines = [(o, o + n * length * u)] + [
        (o + k * length * u, o + k * length * u + depth * v) for k in range(n + 1)
    ]
    spots = [
        (
            "parallel",
            np.array(
                [
                    o + k * length * u,
                    o + (k + 1) * length * u,
                    o + (k + 1) * length * u + depth * v,
                    o + k * length * u + depth * v,
                ]
            ),
        )
        for k in range(n)
    ]
    return lines, spots


def cluster(centre, heading, width=2.6, depth=5.4):
    c, u, v = _frame(centre, heading)
    lines = [(c - depth * v, c + depth * v), (c - width * u, c + width * u)]
    spots = [
        (
            "cluster2x2",
            np.array([c, c + su * width * u, c + su * width * u + sv * depth * v, c + sv * depth * v]),
        )
        for su in (-1, 1)
        for sv in (-1, 1)
    ]
    return lines, spots


def _segments(lines, rng, noise=0.02):
    out = []
    for a, b in lines:
        a = np.asarray(a) + rng.normal(0, noise, 2)
        b = np.asarray(b) + rng.normal(0, noise, 2)
        if rng.random() < 0.5:
            a, b = b, a
        out.append(LineSegment(tuple(a), tuple(b), width=0.12, support=5, frame="map"))
    return out


def _check(layout, seed=0, noise=0.02, min_iou=0.8):
    lines, truth = layout
    rng = np.random.default_rng(seed)
    segs = _segments(lines, rng, noise)
    segs = [segs[k] for k in rng.permutation(len(segs))]
    found = detect_spots(segs)
    assert len(found) == len(truth), f"{len(found)} spots detected, {len(truth)} true"
    used = set()
    for kind, poly in truth:
        g = Polygon(poly)
        ious = [g.intersection(s.shape()).area / g.union(s.shape()).area for s in found]
        k = int(np.argmax(ious))
        assert ious[k] >= min_iou, f"best IoU {ious[k]:.2f} for a {kind} spot"
        assert found[k].type == kind
        assert k not in used
        used.add(k)
    for s in found:
        assert s.polygon.shape == (4, 2) and Polygon(s.polygon).exterior.is_ccw
        assert 0.0 < s.confidence <= 1.0
        assert s.entrance.shape == (2, 2)
    return found


@pytest.mark.parametrize("heading", [0.0, 0.7, -2.0])
def test_perpendicular_row_with_end_line(heading):
    found = _check(perpendicular_row((3, -4), heading, 8), seed=1)
    # the entrance is the aisle side (the open end, at the row origin line)
    o, _u, v = _frame((3, -4), heading)
    for s in found:
        assert abs(float((s.entrance.mean(axis=0) - o) @ v)) < 0.2


def test_perpendicular_row_missing_end_line():
    _check(perpendicular_row((0, 0), 0.3, 6, end_line=False), seed=2)


def test_perpendicular_row_with_double_lines():
    _check(perpendicular_row((0, 0), 1.1, 6, width=2.9, double=0.35), seed=3)


@pytest.mark.parametrize("middle", [True, False])
def test_back_to_back_double_row(middle):
    found = _check(double_row((-5, 2), -0.4, 5, middle_line=middle), seed=4)
    o, _, v = _frame((-5, 2), -0.4)
    for s in found:  # each row's entrance is its aisle side, away from the shared middle
        depth = float((s.entrance.mean(axis=0) - o) @ v)
        assert min(abs(depth), abs(depth - 2 * 5.4)) < 0.2


@pytest.mark.parametrize("theta", [45.0, 60.0])
@pytest.mark.parametrize("end_line", [True, False])
def test_angled_rows(theta, end_line):
    _check(angled_row((1, 1), 0.5, 7, theta, end_line=end_line), seed=5)


def test_parallel_row():
    found = _check(parallel_row((0, 0), 2.5, 5), seed=6)
    o, _u, v = _frame((0, 0), 2.5)
    for s in found:  # the entrance is the long side away from the edge line
        assert float((s.entrance.mean(axis=0) - o) @ v) == pytest.approx(2.5, abs=0.1)


@pytest.mark.parametrize("heading", [0.0, 2.5])
def test_parallel_row_behind_parked_cars(heading):
    """The edge line is mapped only within ~1.2 m of each tick (parked cars hide the rest)."""
    lines, truth = parallel_row((0, 0), heading, 4)
    (e0, e1), ticks = lines[0], lines[1:]
    u = (np.asarray(e1) - e0) / np.linalg.norm(np.asarray(e1) - e0)
    pieces = [(np.asarray(a) - 1.2 * u, np.asarray(a) + 1.2 * u) for a, _ in ticks]
    found = _check((ticks + pieces, truth), seed=7)
    o, _, v = _frame((0, 0), heading)
    for s in found:
        assert float((s.entrance.mean(axis=0) - o) @ v) == pytest.approx(2.5, abs=0.1)


@pytest.mark.parametrize("seed", range(14, 22))  # input orders: either piece may come first
def test_parallel_row_behind_parked_cars_with_a_short_tilted_piece(seed):
    """The edge line seen only around the ticks, the last piece short (1.2 m) and 2° off: its own
    direction would put the other piece 0.28 m off its line; judged on the longer piece's line, the
    two are one edge line and close the stall."""
    lines, truth = parallel_row((0, 0), 0.0, 3)
    ticks = lines[1:]  # the edge line lines[0] is replaced by pieces
    pieces = [((a[0] - 1.2, a[1]), (a[0] + 1.2, a[1])) for a, _ in ticks[:-1]]
    end = np.asarray(ticks[-1][0], float)
    tilt = np.radians(2.0)
    pieces.append((end - 1.2 * np.array([np.cos(tilt), np.sin(tilt)]), end))
    _check((ticks + pieces, truth), seed=seed)


def test_parallel_tick_running_on_past_its_depth():
    """A stray piece joined to one tick makes it 1.2 m too long at the open side: the spot still comes
    out at the other tick's depth."""
    lines, truth = parallel_row((0, 0), 0.0, 3)
    (a, b) = lines[1]
    lines[1] = (a, np.asarray(b) + (0.0, 1.2))
    _check((lines, truth), seed=8)


@pytest.mark.parametrize("heading", [0.0, 2.0])
@pytest.mark.parametrize("which, inferred", [(0, 1), (2, 4)])
def test_separator_seen_short_at_the_open_end(heading, which, inferred):
    """Worn paint: in back-to-back rows, one separator is mapped only over the last 3.2 of 5.4 m of
    one row (from the middle line): the stalls beside that part still come out, full depth. The row's
    first separator is extended within its section (closed by the middle line); one inside the row is
    completed from its two neighbours first. Spots with an inferred side rank lower."""
    lines, truth = double_row((0, 0), heading, 4)
    a, b = (np.asarray(p, float) for p in lines[which])
    lines[which] = (a + 2.2 * (b - a) / np.linalg.norm(b - a), b)
    found = _check((lines, truth), seed=10)
    assert sum(s.confidence < 0.9 for s in found) == inferred


@pytest.mark.parametrize("middle", [True, False])
def test_separator_seen_in_part_between_two_whole_ones(middle):
    """The LRF's view of back-to-back rows: one separator is seen only over 4.5 m of its 10.8 (cars
    hide the rest), another in two pieces; the row completes them from their neighbours, with or
    without the middle line."""
    lines, truth = double_row((0, 0), 0.6, 5, middle_line=middle)
    a, b = (np.asarray(p, float) for p in lines[2])
    u = (b - a) / np.linalg.norm(b - a)
    lines[2] = (a + 1.0 * u, a + 5.5 * u)
    a, b = (np.asarray(p, float) for p in lines[4])
    lines[4] = (a, a + 6.0 * u)
    lines.append((a + 8.5 * u, b))
    _check((lines, truth), seed=13)


def test_parallel_tick_stopping_short_of_the_edge_line():
    """A tick whose last 0.5 m at the edge line is worn away is still closed by the edge line."""
    lines, truth = parallel_row((0, 0), 0.4, 3)
    a, b = (np.asarray(p, float) for p in lines[2])
    lines[2] = (a + 0.5 * (b - a) / np.linalg.norm(b - a), b)
    _check((lines, truth), seed=11)


def test_short_line_beside_a_separator_is_not_extended_into_a_spot():
    """A lone short line (1.5 m, under half a stall's depth) next to a complete row's last separator
    makes no spot."""
    lines, truth = perpendicular_row((0, 0), 0.0, 3)
    lines.append(((3 * 2.7 + 2.7, 4.0), (3 * 2.7 + 2.7, 5.5)))
    _check((lines, truth), seed=12)


@pytest.mark.parametrize("hidden", [1, 3])
def test_separator_hidden_by_a_car(hidden):
    """A separator never seen (a car parked over it): its two stalls are still found, split halfway
    between the separators around it, which the end line closes."""
    lines, truth = perpendicular_row((0, 0), 0.3, 5)
    seps = [k for k, (a, b) in enumerate(lines) if np.linalg.norm(np.asarray(b) - a) < 6.0]
    del lines[seps[hidden]]
    found = _check((lines, truth), seed=9)
    assert sorted(s.confidence for s in found)[1] < 0.8  # the two inferred ones rank lower


def test_separator_missing_from_a_row_of_bare_separators():
    """No end or back line closes the row, and one separator was never seen: the pair around it is two
    of the row's pitches wide and its ends line up, so it is two stalls, split halfway."""
    lines, truth = perpendicular_row((0, 0), 0.4, 5, end_line=False)
    del lines[3]
    found = _check((lines, truth), seed=5, min_iou=0.75)
    assert sorted(s.confidence for s in found)[1] < 0.8  # the two inferred ones rank lower


def test_a_gap_of_two_pitches_with_ragged_ends_is_not_split():
    """The same gap between two separators whose ends do not line up (one runs on by a metre) is not
    taken for two stalls: nothing closes it and nothing says where a hidden separator would be."""
    lines, truth = perpendicular_row((0, 0), 0.0, 5, end_line=False)
    a, b = lines[4]
    lines[4] = (a, (b[0], b[1] + 1.0))
    del lines[3]
    found = detect_spots(_segments(lines, np.random.default_rng(5)))
    gap = Polygon([truth[2][1][0], truth[3][1][1], truth[3][1][2], truth[2][1][3]])  # the two stalls
    assert len(found) == 3
    assert all(gap.intersection(s.shape()).area < 0.1 * gap.area for s in found)


def test_a_line_seen_on_a_car_inside_a_stall_does_not_hide_it():
    """A long line inside a stall, 0.8 m from one separator (paint seen on a parked car's side), bounds
    nothing: it has no neighbour a stall width away, so the stall between the separators is still found.
    """
    lines, truth = perpendicular_row((0, 0), 0.2, 3, end_line=True)
    _o, u, v = _frame((0, 0), 0.2)
    a = 1.9 * u + 0.5 * v
    lines.append((a, a + 4.8 * v))
    _check((lines, truth), seed=6)


def test_parallel_stall_whose_end_tick_is_a_square_row_separator_painted_on():
    """A square row's outermost separator runs on through its end line as the end tick of the parallel
    row beyond, whose edge line that end line is (no curb line mapped): the tick a stall length away
    pairs with the part of the separator beyond the edge line."""
    lines, truth = perpendicular_row((0, 0), 0.0, 3, end_line=True)
    lines[0] = ((0.0, 0.0), (0.0, 5.5 + 2.4))
    lines.append(((6.7, 5.5), (6.7, 7.9)))
    truth.append(("parallel", np.array([[0.0, 5.5], [6.7, 5.5], [6.7, 7.9], [0.0, 7.9]])))
    _check((lines, truth), seed=8)


def test_cluster_2x2():
    _check(cluster((4, 4), 0.9), seed=7)


def test_mixed_map_and_clutter():
    parts = [
        perpendicular_row((0, 0), 0.0, 6),
        angled_row((0, 20), 0.0, 5, 60.0),
        angled_row((30, 20), 0.0, 4, 45.0, end_line=False),
        parallel_row((0, -15), 0.0, 4),
        cluster((35, -2), 0.2),
        double_row((30, -30), np.pi / 2, 3),
        perpendicular_row((-30, 0), 0.1, 4, width=3.0, double=0.4),
    ]
    lines = [line for p in parts for line in p[0]]
    truth = [t for p in parts for t in p[1]]
    # clutter that must not become spots: an isolated long edge line, a lone arrow-like pair of short
    # lines, a lone separator
    lines += [((-40, 40), (40, 40)), ((50, 0), (50, 1.0)), ((50.5, 0), (50.5, 1.0)), ((60, 10), (60, 15.5))]
    _check((lines, truth), seed=8)


def test_detects_nothing_from_nothing_and_follows_the_map():
    assert detect_spots([]) == []
    lines, _truth = perpendicular_row((0, 0), 0.0, 4)
    rng = np.random.default_rng(9)
    half = _segments(lines[:3], rng)  # only three separators mapped so far: two spots
    assert len(detect_spots(half)) == 2
    assert len(detect_spots(_segments(lines, rng))) == 4


def test_spacing_outside_plausible_range_gives_no_spot():
    lines, _ = perpendicular_row((0, 0), 0.0, 4, width=4.5)
    assert detect_spots(_segments(lines, np.random.default_rng(0))) == []
    cfg = SpotConfig(stall_width=(2.2, 5.0))
    assert len(detect_spots(_segments(lines, np.random.default_rng(0)), cfg)) == 4


def parallel_double_row_without_end_ticks(origin, heading, n, length=6.7, depth=2.5, stubs=False):
    """Back-to-back parallel rows on a shared middle line whose outermost ticks are not painted (the
    middle line runs one pitch past the last tick at each end); ``stubs``: a kerb-like 0.8 m stub
    collinear with each missing tick at the rows' outer edge (0.3 m of it along the missing tick)."""
    o, u, v = _frame(origin, heading)
    lines = [(o, o + n * length * u)] + [
        (o + k * length * u - depth * v, o + k * length * u + depth * v) for k in range(1, n)
    ]
    if stubs:
        for k in (0, n):
            for sv in (-1, 1):
                a = o + k * length * u + sv * depth * v
                lines.append((a - sv * 0.3 * v, a + sv * 0.5 * v))
    spots = [
        (
            "parallel",
            np.array(
                [
                    o + k * length * u,
                    o + (k + 1) * length * u,
                    o + (k + 1) * length * u + sv * depth * v,
                    o + k * length * u + sv * depth * v,
                ]
            ),
        )
        for k in range(n)
        for sv in (-1, 1)
    ]
    return lines, spots


@pytest.mark.parametrize("stubs", [False, True])
def test_row_ends_without_painted_ticks(stubs):
    """The end stalls are inferred from the middle line running on by one pitch, also when a short stub
    (a kerb corner seen as paint) lies on the missing tick's line just outside the row."""
    _check(parallel_double_row_without_end_ticks((2, 1), 0.4, 4, stubs=stubs), seed=21, min_iou=0.7)


def test_angled_rows_back_line_overhanging_a_square_row_adds_no_stall():
    """A perpendicular row whose entrance line is the back line of an angled row across it: that line
    runs on past the square row's last separator by the angled row's lean (here 2.4 m, within one
    pitch), which is not an unpainted stall."""
    th, length, n = np.radians(60.0), 5.5, 5
    x0 = 0.3 - length * np.cos(th)  # the angled back line spans x 0.3 .. 15.9 at y = 0
    ang_lines, ang_spots = angled_row((x0, -length * np.sin(th)), 0.0, n, 60.0, length=length)
    perp_lines, perp_spots = perpendicular_row((0.0, 0.0), 0.0, 5)
    _check((ang_lines + perp_lines, ang_spots + perp_spots), seed=23, min_iou=0.7)


def angled_double_row(origin, heading, n, theta_deg, width=2.7, length=6.5, end_separators=True):
    """Back-to-back angled rows as painted in many lots (and by sim.world.lot): one back line along the band's
    whole extent, so it overhangs the separators' back ends by their lean (length·cos θ) at the end they
    lean away from; ``end_separators`` False leaves each row's outermost separators unpainted."""
    o, u, v = _frame(origin, heading)
    th = np.radians(theta_deg)
    pitch, lean, depth = width / np.sin(th), length * np.cos(th), length * np.sin(th)
    back = o + depth * v  # the shared back line, at the band's middle
    lines = [(back, back + (n * pitch + lean) * u)]
    spots = []
    for sv in (-1, 1):  # the south row's entrance at -depth, the north row's at +depth (mirrored)
        entr = back - sv * depth * v
        for k in range(n + 1):
            a, b = entr + k * pitch * u, back + (k * pitch + lean) * u
            if end_separators or 0 < k < n:
                lines.append((a, b))
        for k in range(n):
            a0, a1 = entr + k * pitch * u, entr + (k + 1) * pitch * u
            spots.append(
                (
                    "angled",
                    np.array([a0, a1, back + ((k + 1) * pitch + lean) * u, back + (k * pitch + lean) * u]),
                )
            )
    return lines, spots


@pytest.mark.parametrize("theta", [45.0, 60.0])
@pytest.mark.parametrize("end_separators", [True, False])
def test_angled_double_row_with_a_full_back_line(theta, end_separators):
    """The back line's overhang by the lean is no stall (at 60° it is about one pitch); with the outermost
    separators unpainted, the end stalls are inferred at both ends."""
    _check(angled_double_row((1, 2), 0.3, 4, theta, end_separators=end_separators), seed=31, min_iou=0.7)


@pytest.mark.parametrize("theta", [45.0, 60.0])
def test_angled_double_row_with_one_row_s_end_separators_unpainted(theta):
    """The south row's outermost separators are painted, the north row's are not: the north row's end
    stalls are inferred from the back line's overhang although that overhang is also the edge of the
    south row's end stalls (an angled row's expected overhang holds its lean; only a square row's is
    barred by an angled stall across the line)."""
    lines, truth = angled_double_row((1, 2), 0.3, 4, theta)
    n, north = 4, lines[1 + 5 :]  # the back line, the south row's 5 separators, the north row's 5
    lines = lines[: 1 + 5] + north[1:n]
    _check((lines, truth), seed=32, min_iou=0.7)


def test_separator_beside_one_running_on_through_a_back_to_back_row():
    """A row of 4 stalls whose first three separators run on through a second, shorter row behind it
    (one line of two stall depths, crossed by the shared back line): the stall between a long and a short
    separator is found although their lengths differ twofold."""
    o, u, v = _frame((4, -3), 0.6)
    w, depth = 2.7, 5.5
    lines = [(o + k * w * u, o + k * w * u + 2 * depth * v) for k in range(3)]
    lines += [(o + k * w * u, o + k * w * u + depth * v) for k in (3, 4)]
    lines.append((o + depth * v, o + 4 * w * u + depth * v))  # the shared back line
    spots = [
        (
            "perpendicular",
            np.array(
                [
                    o + k * w * u,
                    o + (k + 1) * w * u,
                    o + (k + 1) * w * u + depth * v,
                    o + k * w * u + depth * v,
                ]
            ),
        )
        for k in range(4)
    ]
    spots += [
        ("perpendicular", np.array([b, b + w * u, b + w * u + depth * v, b + depth * v]))
        for b in (o + depth * v, o + w * u + depth * v)
    ]
    _check((lines, spots), seed=41)


def test_stray_fragments_beside_lines_do_not_hide_spots():
    parts = [perpendicular_row((0, 0), 0.2, 6), parallel_row((0, -20), 0.2, 4)]
    lines = [line for p in parts for line in p[0]]
    truth = [t for p in parts for t in p[1]]
    rng = np.random.default_rng(11)
    strays = []
    for a, b in lines[:12]:  # a short parallel fragment 0.4-1.2 m beside many lines
        a, b = np.asarray(a), np.asarray(b)
        u = (b - a) / np.linalg.norm(b - a)
        c = (
            a
            + u * rng.uniform(0.3, 0.7) * np.linalg.norm(b - a)
            + np.array([-u[1], u[0]]) * rng.choice([-1, 1]) * rng.uniform(0.4, 1.2)
        )
        h = rng.uniform(0.5, 0.9)
        strays.append((c - h * u, c + h * u))
    _check((lines + strays, truth), seed=12)


def test_generated_lots_through_the_line_map():
    """The lot generator's markings, observed noisy and in fragments, go through the line map, then spot
    detection recovers every spot of a mixed lot."""
    lot_mod = pytest.importorskip("sim.world.lot")
    lot = lot_mod.generate_lot(
        lot_mod.LotConfig(layout="mixed", rows=7, double_lines=True), np.random.default_rng(0)
    )
    found = detect_spots(_observed(lot, np.random.default_rng(1), noise=0.03))
    truth = [(s.type, s.polygon) for s in lot.spots]
    assert len(found) == len(truth)
    for kind, poly in truth:
        g = Polygon(poly)
        best = max(found, key=lambda s: g.intersection(s.shape()).area / g.union(s.shape()).area)
        assert g.intersection(best.shape()).area / g.union(best.shape()).area >= 0.8 and best.type == kind


def test_worn_lines_in_pieces():
    """Every line broken into 2-3 pieces with gaps of 0.3-1.0 m (worn paint the line map cannot bridge)."""
    parts = [
        perpendicular_row((0, 0), 0.4, 6),
        angled_row((0, 25), 0.4, 4, 45.0),
        parallel_row((-20, -20), 0.4, 3),
        double_row((40, 0), 0.4, 3),
    ]
    lines = [line for p in parts for line in p[0]]
    truth = [t for p in parts for t in p[1]]
    rng = np.random.default_rng(13)
    pieces = []
    for a, b in lines:
        a, b = np.asarray(a), np.asarray(b)
        length = np.linalg.norm(b - a)
        while True:  # 1-2 gaps of 0.3-1.0 m, every piece at least 0.5 m long
            n_gaps = 1 if length < 4.0 else int(rng.integers(1, 3))
            gaps = rng.uniform(0.3, 1.0, n_gaps)
            cuts = np.sort(rng.uniform(0.0, length - gaps.sum(), n_gaps))
            ends = np.concatenate(([0.0], cuts + np.cumsum(gaps) - gaps, [length - gaps.sum()]))
            if np.all(np.diff(ends) >= 0.5):
                break
        t = 0.0
        for k in range(n_gaps + 1):
            t1 = t + (ends[k + 1] - ends[k])
            pieces.append((a + t / length * (b - a), a + t1 / length * (b - a)))
            t = t1 + (gaps[k] if k < n_gaps else 0.0)
    _check((pieces, truth), seed=14)


def _observed(lot, rng, noise=0.02):
    """The lot's markings as the line map holds them after noisy (``noise`` [m] per end), fragmented
    observations: three passes over each, in pieces of 1–3 m overlapping by up to 0.3 m."""
    from mapping.line_map import LineMap
    from perception.geometry import Pose2

    obs = []
    for m in lot.markings:
        u = (m.p1 - m.p0) / m.length
        for _ in range(3):
            t = 0.0
            while True:
                t1 = min(m.length, t + rng.uniform(1.0, 3.0))
                a, b = m.p0 + u * t + rng.normal(0, noise, 2), m.p0 + u * t1 + rng.normal(0, noise, 2)
                obs.append(LineSegment(tuple(a), tuple(b), m.width, 2, "map"))
                if t1 >= m.length:
                    break
                t = t1 - rng.uniform(0.0, 0.3)
    lm = LineMap()
    for k in rng.permutation(len(obs)):
        lm.update([obs[k]], Pose2())
    return lm.segments()


GEOMETRIES = {
    "isolated 2x2 cluster": dict(layout="cluster2x2", rows=2, spots_per_row=2),
    "angled 80 deg": dict(layout="angled", rows=2, spots_per_row=4, angle_deg=80.0, angled_length=5.6),
    "angled 31 deg, no back lines": dict(
        layout="angled", rows=1, spots_per_row=3, angle_deg=31.0, angled_length=7.9, back_lines=False
    ),
    "parallel ticks, no edge line": dict(layout="parallel", rows=2, spots_per_row=2, back_lines=False),
    "parallel rows, no end ticks": dict(layout="parallel", rows=2, spots_per_row=2, end_lines=False),
    "isolated 2x2 cluster, no end lines": dict(layout="cluster2x2", rows=2, spots_per_row=2, end_lines=False),
    "angled rows of two, outer separators unpainted": dict(
        layout="angled", rows=2, spots_per_row=2, angle_deg=60.0, end_lines=False
    ),
    "angled row of two at 45 deg, outer separators unpainted": dict(
        layout="angled", rows=1, spots_per_row=2, angle_deg=45.0, end_lines=False
    ),
    "perpendicular row of two, outer separators unpainted": dict(
        layout="perpendicular", rows=1, spots_per_row=2, end_lines=False
    ),
    "two parallel stalls back to back": dict(layout="parallel", rows=2, spots_per_row=1),
}


@pytest.mark.parametrize("name", sorted(GEOMETRIES))
def test_types_from_their_own_geometry(name):
    """Spots typed by what the paint shows alone: an isolated block of four is a 2×2 cluster, angled rows
    from 30° to 80° are angled, bare parallel ticks (no edge line) bound parallel stalls."""
    lot_mod = pytest.importorskip("sim.world.lot")
    lot = lot_mod.generate_lot(lot_mod.LotConfig(**GEOMETRIES[name], occupancy=0.0), np.random.default_rng(3))
    found = detect_spots(_observed(lot, np.random.default_rng(4)))
    assert len(found) == len(lot.spots)
    for s in lot.spots:
        g = Polygon(s.polygon)
        best = max(found, key=lambda f: g.intersection(f.shape()).area / g.union(f.shape()).area)
        assert g.intersection(best.shape()).area / g.union(best.shape()).area >= 0.8, s.id
        assert best.type == s.type, (s.id, best.type)


@pytest.mark.parametrize("heading", [0.0, 1.1])
def test_a_square_row_with_ragged_far_ends_is_perpendicular(heading):
    """No back line, and the separators' far ends run on by up to 0.9 m (their paint runs on, or the
    map's ends overshoot), so every pair's far end leans 5°: the row's aisle edge is straight and
    square to the separators, so the row is perpendicular however the pairs' far ends lean."""
    lines, truth = perpendicular_row((2, 1), heading, 4, end_line=False)
    _, _u, v = _frame((2, 1), heading)
    over = [0.3, 0.45, 0.9, 0.45, 0.0]
    lines = [(a, b + k * v) for (a, b), k in zip(lines, over)]
    found = _check((lines, truth), seed=3, min_iou=0.75)
    assert {s.type for s in found} == {"perpendicular"}


def test_an_angled_row_keeps_its_angle_from_its_straight_edge():
    lines, truth = angled_row((1, 1), 0.3, 4, 80.0, end_line=False)
    found = _check((lines, truth), seed=4, min_iou=0.75)
    assert {s.type for s in found} == {"angled"}
