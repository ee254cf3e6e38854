"""Pose-based line clustering on PPHT fragments of known lines rasterised into a noisy BEV mask."""

import functools

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from perception.camera import BevSpec
from perception.clustering import (
    ClusterConfig,
    canonical_fragments,
    cluster_fragments,
    fit_line,
    pairwise_metrics,
)
from perception.lines import detect_fragments, fragment_components

SPEC = BevSpec()


def rasterise(lines, rng, drop=0.02, edge_noise=0.005, n_gaps=2):
    """BEV mask (0/255) of painted lines ``(p0, p1, width)`` [m]: ragged edges (per-pixel width noise),
    random pixel dropouts and a few short gaps (0.05-0.2 m) across each line, at least 0.6 m from its ends."""
    out = np.zeros(SPEC.shape, np.uint8)
    for a, b, w in lines:
        a, b = np.asarray(a, float), np.asarray(b, float)
        rc = SPEC.base_to_bev(np.array([a, b]))
        r0, c0 = np.maximum(np.floor(rc.min(axis=0)).astype(int) - 6, 0)
        r1, c1 = np.ceil(rc.max(axis=0)).astype(int) + 7
        rr, cc = np.mgrid[r0:r1, c0:c1]
        xy = SPEC.bev_to_base(np.column_stack((rr.ravel(), cc.ravel())))
        length = np.hypot(*(b - a))
        u = (b - a) / length
        t, s = (xy - a) @ u, (xy - a) @ np.array([-u[1], u[0]])
        on = (t >= 0) & (t <= length) & (np.abs(s) <= w / 2 + rng.normal(0, edge_noise, len(xy)))
        for k in range(n_gaps if length > 2.0 else 0):  # one gap in each of n_gaps sections
            g0 = rng.uniform(0.6, length / n_gaps - 0.6) + k * length / n_gaps
            on &= ~((t > g0) & (t < g0 + rng.uniform(0.05, 0.2)))
        on &= rng.random(len(xy)) > drop
        win = out[r0:r1, c0:c1]
        win[on.reshape(rr.shape)[: win.shape[0], : win.shape[1]]] = 255
    return out


def scene(rng, **noise):
    """Known lines (p0, p1, width) and their PPHT fragments: a long aisle line, stall lines meeting it (T
    junctions), a double line with a 0.1 m gap, a near-parallel neighbour (0.3 deg off, 0.1 m gap at its
    closest), and a separate dash 0.6 m after a line end. The whole layout is rotated/shifted at random."""
    base = [
        ((1.5, 1.2), (8.0, 1.2), 0.1),
        ((3.0, 1.2), (3.0, 4.0), 0.1),  # stall lines end on the aisle line's centre line
        ((5.5, 1.2), (5.5, 4.0), 0.1),
        ((2.0, -0.1), (7.5, -0.1), 0.1),
        ((2.0, 0.1), (7.5, 0.1), 0.1),  # double line: centres 0.2 apart, gap 0.1
        ((2.0, -2.0), (6.0, -2.0), 0.12),
        ((2.0, -2.21), (6.0, -2.21 - 4.0 * np.tan(np.radians(0.3))), 0.1),  # near-parallel neighbour
        ((6.6, -2.0), (7.6, -2.0), 0.12),  # separate dash
    ]
    yaw, t = rng.uniform(-0.15, 0.15), np.array([rng.uniform(0.3, 0.6), rng.uniform(-0.3, 0.3)])
    r = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    lines = [(r @ np.asarray(a) + t, r @ np.asarray(b) + t, w) for a, b, w in base]
    bev = rasterise(lines, rng, **noise)
    frags = detect_fragments(bev, SPEC)
    return lines, frags, fragment_components(frags, cv2.connectedComponents(bev, connectivity=8)[1], SPEC)


@functools.cache
def cached_scene(seed, drop=0.02, edge_noise=0.005):
    return scene(np.random.default_rng(seed), drop=drop, edge_noise=edge_noise)


def endpoint_errors(lines, segs):
    """For each GT line the matched segment's max endpoint error [m] (matching by nearest centre)."""
    errs = []
    for a, b, _ in lines:
        a, b = np.asarray(a), np.asarray(b)
        mid = (a + b) / 2
        seg = min(segs, key=lambda s: np.hypot(*((np.asarray(s.p0) + np.asarray(s.p1)) / 2 - mid)))
        p0, p1 = np.asarray(seg.p0), np.asarray(seg.p1)
        e = min(max(np.hypot(*(p0 - a)), np.hypot(*(p1 - b))), max(np.hypot(*(p0 - b)), np.hypot(*(p1 - a))))
        errs.append(e)
    return np.asarray(errs)


@pytest.mark.parametrize("seed", range(12))
def test_fragments_come_back_as_one_segment_per_line_within_2cm(seed):
    lines, frags, comps = cached_scene(seed)
    segs = cluster_fragments(frags, ClusterConfig(), comps)
    assert len(segs) == len(lines)
    errs = endpoint_errors(lines, segs)
    long_ = np.array([np.hypot(*(b - a)) >= 2.0 for a, b, _ in lines])
    assert errs[long_].max() <= 0.02, errs
    assert errs[~long_].max() <= 0.03, errs  # a 1 m x 0.12 m dash has a less certain direction
    assert sum(s.support for s in segs) == len(frags)
    for s in segs:
        assert 0.06 <= s.width <= 0.2
        assert s.frame == "base_link"


def test_harsher_noise_endpoint_statistics():
    """Ragged edges of 1 cm (1 sigma) and 5 % dropouts: p95 endpoint error still <= 2 cm, none > 4 cm."""
    errs, n_wrong = [], 0
    for seed in range(12):
        lines, frags, comps = cached_scene(seed, drop=0.05, edge_noise=0.01)
        segs = cluster_fragments(frags, ClusterConfig(), comps)
        n_wrong += len(segs) != len(lines)
        if len(segs) == len(lines):
            errs.append(endpoint_errors(lines, segs))
    errs = np.concatenate(errs)
    assert n_wrong <= 1
    assert np.quantile(errs, 0.95) <= 0.02 and errs.max() <= 0.04


def test_double_line_stays_two_and_gapped_line_joins():
    rng = np.random.default_rng(100)
    double = [((2.0, -0.1), (7.5, -0.1), 0.1), ((2.0, 0.1), (7.5, 0.1), 0.1)]
    bev = rasterise(double, rng)
    frags = detect_fragments(bev, SPEC)
    comps = fragment_components(frags, cv2.connectedComponents(bev, connectivity=8)[1], SPEC)
    for c in (comps, None):  # with and without the mask's connectivity
        segs = cluster_fragments(frags, ClusterConfig(), c)
        assert len(segs) == 2
        assert sorted(round(s.p0[1], 2) for s in segs) == [-0.1, 0.1]
    # the clustering can fail: with a loose offset threshold the double line merges into one
    assert len(cluster_fragments(frags, ClusterConfig(max_offset=0.3), comps)) == 1
    # a line broken by a 0.25 m gap is one line; by a 0.6 m gap two
    one = [[(1.0, 0.0), (3.0, 0.0)], [(3.25, 0.0), (5.0, 0.0)]]
    assert len(cluster_fragments(np.asarray(one))) == 1
    two = [[(1.0, 0.0), (3.0, 0.0)], [(3.6, 0.0), (5.0, 0.0)]]
    assert len(cluster_fragments(np.asarray(two))) == 2


def test_diagonal_fragment_inside_a_band_is_absorbed():
    along = [[(1.0, y), (4.0, y)] for y in (-0.04, -0.02, 0.0, 0.02, 0.04)]
    diag = [[(2.0, -0.04), (2.3, 0.04)]]  # 15 deg off, inside the paint
    segs = cluster_fragments(np.asarray(along + diag))
    assert len(segs) == 1 and segs[0].support == 6
    # ends half a pixel beyond the last fragment ends (PPHT ends on pixel centres)
    np.testing.assert_allclose([segs[0].p0, segs[0].p1], [[0.99, 0.0], [4.01, 0.0]], atol=1e-3)


def test_pairwise_metrics_golden():
    f = np.array(
        [
            [[0.0, 0.0], [1.0, 0.0]],
            [[1.5, 0.05], [2.5, 0.05]],  # same direction, 0.05 offset, 0.5 gap
            [[0.5, -1.0], [0.5, 1.0]],  # perpendicular
            [[0.2, 0.0], [0.8, 0.0]],  # inside the first: overlap 0.6
        ]
    )
    dth, perp, gap = pairwise_metrics(f)
    assert dth[0, 1] == pytest.approx(0.0) and dth[0, 2] == pytest.approx(np.pi / 2)
    assert perp[0, 1] == pytest.approx(0.05) and gap[0, 1] == pytest.approx(0.5)
    assert gap[0, 3] == pytest.approx(-0.6)
    np.testing.assert_allclose(dth, dth.T)
    np.testing.assert_allclose(perp, perp.T, atol=1e-12)
    np.testing.assert_allclose(gap, gap.T, atol=1e-12)
    # direction is undirected: a flipped fragment has zero angle difference
    flipped = pairwise_metrics(np.array([f[0], f[0][::-1]]))[0]
    assert flipped[0, 1] == pytest.approx(0.0)


def test_fit_line_centre_width_and_endpoints():
    frags = np.array([[[0.0, -0.04], [2.0, -0.04]], [[0.0, 0.04], [2.0, 0.04]], [[0.5, 0.0], [1.5, 0.0]]])
    seg = fit_line(frags)
    np.testing.assert_allclose([seg.p0, seg.p1], [[-0.01, 0.0], [2.01, 0.0]], atol=1e-12)
    assert seg.width == pytest.approx(0.1) and seg.support == 3


def test_empty_and_degenerate_input():
    assert cluster_fragments(np.zeros((0, 2, 2))) == []
    assert cluster_fragments(np.array([[[1.0, 1.0], [1.0, 1.0]]])) == []
    assert len(canonical_fragments(np.array([[[1.0, 1.0], [1.0, 1.0]], [[0, 0], [1, 0]]]))) == 1


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 5), data=st.data())
def test_result_does_not_depend_on_input_order_or_orientation(seed, data):
    _, frags, comps = cached_scene(seed)
    order = list(data.draw(st.permutations(range(len(frags)))))
    flips = data.draw(st.lists(st.booleans(), min_size=len(frags), max_size=len(frags)))
    shuffled = frags[order].copy()
    shuffled[flips] = shuffled[flips][:, ::-1]
    cfg = ClusterConfig()
    assert cluster_fragments(shuffled, cfg, comps[order]) == cluster_fragments(frags, cfg, comps)
    assert cluster_fragments(shuffled, cfg) == cluster_fragments(frags, cfg)


def test_two_lines_meeting_at_a_small_angle_stay_two():
    """An 80° separator running into a square tick across the back line, chained by fragments across the
    junction (each within the angle gate of the next): two lines, each straight."""
    from perception.clustering import ClusterConfig, cluster_fragments

    rng = np.random.default_rng(0)
    th = np.radians(80.0)
    sep_dir = np.array([np.cos(th), np.sin(th)])
    junction = np.array([1.0, 5.5])
    frags = []
    for t in np.arange(0.0, 5.0, 0.5):  # the separator, up to the junction
        a = junction - sep_dir * (5.5 - t)
        frags.append([a, a + sep_dir * 0.6])
    for t in np.arange(0.0, 2.0, 0.5):  # the tick beyond it, straight up
        a = junction + np.array([0.0, 0.1 + t])
        frags.append([a, a + np.array([0.0, 0.6])])
    for k, ang in enumerate(np.radians([82.0, 84.5, 87.0])):  # across the junction
        a = junction + np.array([0.0, -0.6 + 0.3 * k])
        frags.append([a, a + 0.6 * np.array([np.cos(ang), np.sin(ang)])])
    frags = np.array(frags) + rng.normal(0.0, 0.005, (len(frags), 2, 2))
    lines = cluster_fragments(frags, ClusterConfig(snap_junctions=False))
    long = sorted((s for s in lines if s.length > 1.0), key=lambda s: s.length)
    assert len(long) == 2
    angles = sorted(np.degrees(abs(np.arctan2(s.p1[1] - s.p0[1], s.p1[0] - s.p0[0]))) % 180 for s in long)
    assert angles[0] == pytest.approx(80.0, abs=2.0) and angles[1] == pytest.approx(90.0, abs=2.0)
    assert all(s.width <= 0.3 for s in long)
