"""Laser guideline extraction on synthetic vertical scans ray-cast against a known lot."""

import numpy as np
import pytest

from perception.geometry import Mount, Pose2
from perception.guidelines import (
    GROUND,
    GUIDELINE,
    OBJECT,
    GuidelineConfig,
    accumulate,
    detect_guidelines,
    extract_spots,
    fit_intensity_line,
    guideline_mask,
    split_scan,
)

MOUNT = Mount(x=0.3, y=0.0, z=1.30, roll=np.radians(90.0), yaw=np.radians(90.0))
SPOT_W, DEPTH, ENTRANCE, LINE_W = 2.7, 5.5, 3.0, 0.12
DIVIDERS_X = [1.0 + k * SPOT_W for k in range(6)]  # left-side dividers, lines along y
# vehicles (box: x0, x1, y0, y1, height) in spots 1 and 3 (0-based), none elsewhere
CARS = [
    (DIVIDERS_X[1] + 0.45, DIVIDERS_X[2] - 0.45, ENTRANCE + 0.4, ENTRANCE + 4.9, 1.5),
    (DIVIDERS_X[3] + 0.50, DIVIDERS_X[4] - 0.40, ENTRANCE + 0.2, ENTRANCE + 4.6, 1.4),
    (DIVIDERS_X[4] + 0.60, DIVIDERS_X[5] - 0.60, ENTRANCE + 4.5, ENTRANCE + 4.7, 0.15),  # a wheel stop
    (DIVIDERS_X[0] - 1.0, DIVIDERS_X[-1] + 1.0, ENTRANCE + DEPTH + 0.3, ENTRANCE + DEPTH + 0.6, 0.15),
]  # back curb


def _paint(x, y):
    on_div = np.zeros_like(x, dtype=bool)
    for dx in DIVIDERS_X:
        on_div |= (np.abs(x - dx) <= LINE_W / 2) & (y >= ENTRANCE) & (y <= ENTRANCE + DEPTH)
    back = (np.abs(y - (ENTRANCE + DEPTH)) <= LINE_W / 2) & (x >= DIVIDERS_X[0]) & (x <= DIVIDERS_X[-1])
    return on_div | back


def _scan(robot_x, rng, n=1081):
    """Ray-cast one scan of the UTM-30LX-like LRF from a robot at (robot_x, 0) heading +x."""
    angles = np.radians(np.linspace(-135.0, 135.0, n))
    o = MOUNT.translation + np.array([robot_x, 0.0, 0.0])
    d = np.column_stack((np.cos(angles), np.sin(angles), np.zeros(n))) @ MOUNT.rotation.T
    t = np.full(n, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        tg = np.where(d[:, 2] < -1e-9, -o[2] / d[:, 2], np.inf)
    t = np.minimum(t, tg)
    is_car = np.zeros(n, dtype=bool)
    for x0, x1, y0, y1, h in CARS:
        lo, hi = np.array([x0, y0, 0.0]), np.array([x1, y1, h])
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (lo - o) / d, (hi - o) / d
        tmin = np.nanmax(np.minimum(t1, t2), axis=1)
        tmax = np.nanmin(np.maximum(t1, t2), axis=1)
        hit = (tmax >= tmin) & (tmax > 0) & (tmin < t)
        is_car |= hit
        t = np.where(hit, np.maximum(tmin, 0.0), t)
    t[t > 30.0] = np.nan
    p = o + d * np.nan_to_num(t)[:, None]
    paint = _paint(p[:, 0], p[:, 1]) & ~is_car
    inten = np.where(paint, 0.85 - 0.012 * t, 0.35 - 0.008 * t) + rng.normal(0, 0.02, n)
    inten = np.where(is_car, 0.5, inten)
    ranges = t + rng.normal(0, 0.01, n)
    return ranges, angles, inten


def _drive(rng, x0=-1.0, x1=16.0, step=0.025):
    splits, poses = [], []
    for x in np.arange(x0, x1, step):
        r, a, i = _scan(x, rng)
        splits.append(split_scan(r, a, MOUNT, i, range_min=0.1, range_max=30.0))
        poses.append(Pose2(float(x), 0.0, 0.0))
    return splits, poses


def test_split_scan_puts_beams_in_base_link_yz_plane():
    s = split_scan(np.array([1.0, 1.3, 2.0, np.nan]), np.radians([0.0, -90.0, 90.0, 10.0]), MOUNT, np.ones(4))
    assert len(s.points) == 3  # NaN dropped
    np.testing.assert_allclose(s.points[0], [0.3, 1.0, 1.3], atol=1e-12)  # beam 0 points left
    np.testing.assert_allclose(s.points[1], [0.3, 0.0, 0.0], atol=1e-12)  # -90° points straight down
    np.testing.assert_allclose(s.points[2], [0.3, 0.0, 3.3], atol=1e-12)  # +90° points up
    assert s.ground.tolist() == [False, True, False]


def test_intensity_line_ignores_bright_minority():
    rng = np.random.default_rng(0)
    r = rng.uniform(1.3, 15.0, 2000)
    i = 0.4 - 0.01 * r + rng.normal(0, 0.01, r.size)
    paint = rng.random(r.size) < 0.3
    i[paint] += 0.4
    a, b, sigma = fit_intensity_line(r, i)
    assert a == pytest.approx(-0.01, abs=0.001)
    assert b == pytest.approx(0.4, abs=0.01)
    assert sigma == pytest.approx(0.01, rel=0.3)
    m = guideline_mask(r, i)
    assert (m == paint).mean() > 0.99


def test_fixed_intensity_line_is_used_as_given():
    r = np.array([1.0, 2.0, 3.0])
    i = np.array([0.5, 0.5, 0.5])
    assert guideline_mask(r, i, GuidelineConfig(intensity_line=(0.0, 0.6))).tolist() == [False] * 3
    assert guideline_mask(r, i, GuidelineConfig(intensity_line=(-0.1, 0.6))).tolist() == [False, True, True]


def test_drive_past_lot_finds_dividers_spots_and_vehicles():
    rng = np.random.default_rng(1)
    splits, poses = _drive(rng)
    cloud, lines, spots = extract_spots(splits, poses)
    assert set(np.unique(cloud.labels)) <= {GROUND, GUIDELINE, OBJECT}
    left = [g for g in lines if g.side == 1]
    assert len(left) == len(DIVIDERS_X)
    for g, x in zip(left, DIVIDERS_X):
        assert g.centroid[0] == pytest.approx(x, abs=0.03)
        assert g.p0[1] == pytest.approx(ENTRANCE, abs=0.1)  # the near end is the spot entrance
        assert abs(g.p1[0] - g.p0[0]) < 0.05  # runs along y, like the painted divider
    assert len(spots) == len(DIVIDERS_X) - 1
    occupied = [s.occupied for s in spots]
    assert occupied == [False, True, False, True, False]  # the wheel stop and the curb are not vehicles
    for s in spots:
        assert s.bounds.width == pytest.approx(SPOT_W, abs=0.05)
        if s.occupied:
            car = CARS[0] if s.bounds.lower.centroid[0] < DIVIDERS_X[2] else CARS[1]
            p = s.vehicle_points
            assert len(p) > 100
            assert p[:, 0].min() >= car[0] - 0.05 and p[:, 0].max() <= car[1] + 0.05
            assert p[:, 2].min() >= GuidelineConfig().height_threshold


def test_result_does_not_depend_on_scan_order():
    rng = np.random.default_rng(2)
    splits, poses = _drive(rng, 0.0, 9.0, 0.05)
    _, a, _ = extract_spots(splits, poses)
    order = np.random.default_rng(3).permutation(len(splits))
    _, b, _ = extract_spots([splits[k] for k in order], [poses[k] for k in order])
    assert len(a) == len(b) == 4
    np.testing.assert_allclose(
        [(*g.centroid, g.side) for g in a], [(*g.centroid, g.side) for g in b], atol=1e-9
    )


def test_no_paint_and_empty_input_give_nothing():
    rng = np.random.default_rng(4)
    r = np.full(50, 2.0) + rng.normal(0, 0.01, 50)
    s = split_scan(r, np.radians(np.linspace(-80, -100, 50)), MOUNT, 0.3 + rng.normal(0, 0.01, 50))
    cloud = accumulate([s], [Pose2()])
    assert detect_guidelines(cloud) == []
    cloud, lines, spots = extract_spots([], [])
    assert lines == [] and spots == []
    with pytest.raises(ValueError, match="poses"):
        accumulate([s], [])


def test_intensity_curve_follows_a_nonlinear_falloff():
    """Asphalt intensity falling as range^-1.5 (a straight line cannot follow it); 3 % paint returns
    3× brighter. The curve's median tracks the asphalt and paint lies far above it, asphalt not."""
    from perception.guidelines import IntensityCurve

    rng = np.random.default_rng(3)
    r = rng.uniform(1.3, 9.0, 200_000)
    paint = rng.random(len(r)) < 0.03
    base = 0.25 * (1.3 / r) ** 1.5
    i = np.where(paint, 3.0, 1.0) * base * (1 + rng.normal(0, 0.08, len(r)))
    curve = IntensityCurve()
    for k in range(0, len(r), 1000):  # in scan-sized batches
        curve.add(r[k : k + 1000], i[k : k + 1000])
    c, med, _ = curve.fit()
    truth = 0.25 * (1.3 / c) ** 1.5
    assert np.all(np.abs(med - truth) <= 0.04 * truth + 0.002)
    res = curve.residual(r, i)
    assert np.mean(res[paint] > 4.0) > 0.98 and np.mean(res[~paint] > 4.0) < 0.002
    # the paper's straight line on the same returns marks far asphalt as paint or near paint as asphalt
    line = guideline_mask(r, i)
    assert np.mean(line[~paint]) > 0.01 or np.mean(line[paint]) < 0.9
    # in a real sensor's raw units (a Hokuyo reports counts) the same returns classify the same way
    raw = IntensityCurve()
    for k in range(0, len(r), 1000):
        raw.add(r[k : k + 1000], 5000.0 * i[k : k + 1000])
    assert np.mean((raw.residual(r, 5000.0 * i) > 4.0) == (res > 4.0)) > 0.999
    assert len(IntensityCurve().fit()[0]) == 0 and np.isnan(IntensityCurve().residual([2.0], [0.1])).all()


def test_paint_lines_from_scattered_returns():
    """Paint returns along three lines, sparse (every 0.15 m, as the LRF's beams fall on the ground
    7 m to the side) and jittered by 3 cm, plus false returns scattered away from them: the three
    lines come back, endpoints within 12 cm (a false return in line with a line's end, within the gap
    PPHT bridges, would extend it)."""
    from perception.guidelines import paint_lines

    rng = np.random.default_rng(4)
    lines = [((0.0, 0.0), (0.0, 5.5)), ((2.7, 0.0), (2.7, 5.5)), ((-0.5, 5.5), (3.2, 5.5))]
    pts = []
    for a, b in lines:
        a, b = np.array(a), np.array(b)
        t = np.linspace(0.0, 1.0, int(np.linalg.norm(b - a) / 0.15) + 1)
        pts.append(a + t[:, None] * (b - a) + rng.normal(0, 0.03, (len(t), 2)))
    noise = rng.uniform(-3, 6, (40, 2))  # false returns, 0.3 per m², not within 0.5 m of a line

    def dist(q, a, b):
        a, b = np.array(a), np.array(b)
        t = np.clip((q - a) @ (b - a) / ((b - a) @ (b - a)), 0.0, 1.0)
        return float(np.linalg.norm(q - (a + t * (b - a))))

    pts.append(np.array([q for q in noise if min(dist(q, a, b) for a, b in lines) > 0.5]))
    found = paint_lines(np.vstack(pts))
    assert len(found) == 3
    for a, b in lines:
        a, b = np.array(a), np.array(b)
        err = min(
            max(np.linalg.norm(np.array(s.p0) - a), np.linalg.norm(np.array(s.p1) - b))
            for s in found
            for s in (s, type(s)(s.p1, s.p0, s.width, s.support, s.frame))
        )
        assert err < 0.12
    assert all(s.frame == "map" for s in found)
    assert paint_lines(np.zeros((0, 2))) == []
