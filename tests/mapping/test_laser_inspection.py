"""mapping.laser_inspection: vertical-LRF points accumulated at the pose; laser occupancy; fusion."""

import math

import numpy as np
import pytest

from mapping.laser_inspection import InspectionConfig, LrfInspector, fuse, laser_only
from perception.geometry import Pose2
from robot.config import LrfConfig
from robot.hal import LaserScan

MOUNT = LrfConfig().mount.to_mount()
BOX = (2.0, 3.8, 2.0, 6.5, 1.45)  # x0, x1, y0, y1, height [m, map]: a vehicle left of the path


def _beams(x: float, n: int = 1081):
    """The LRF's beam angles, world directions and origin from base_link at (x, 0, yaw 0), and each
    beam's range to the ground plane (inf where it points up)."""
    ang = -math.radians(135) + math.radians(0.25) * np.arange(n)
    d = np.column_stack((np.cos(ang), np.sin(ang), np.zeros(n))) @ MOUNT.rotation.T
    o = np.array([x, 0.0, 0.0]) + MOUNT.translation
    with np.errstate(divide="ignore", invalid="ignore"):
        tg = np.where(d[:, 2] < -1e-9, -o[2] / d[:, 2], np.inf)
    return ang, d, o, tg


def scan_at(x: float, rng) -> LaserScan:
    """Ray-cast one vertical scan from base_link at (x, 0, yaw 0) against the ground and BOX."""
    ang, d, o, tg = _beams(x)
    n = len(ang)
    r = np.full(n, np.nan)
    with np.errstate(divide="ignore", invalid="ignore"):
        lo, hi = np.array([BOX[0], BOX[2], 0.0]), np.array([BOX[1], BOX[3], BOX[4]])
        t1, t2 = (lo - o) / d, (hi - o) / d
        tn, tf = np.nanmax(np.minimum(t1, t2), axis=1), np.nanmin(np.maximum(t1, t2), axis=1)
    tb = np.where((tf >= tn) & (tn > 0), tn, np.inf)
    t = np.minimum(tg, tb)
    ok = np.isfinite(t) & (t < 30)
    r[ok] = t[ok] + rng.normal(0, 0.01, ok.sum())
    return LaserScan(
        0.0,
        "lrf",
        float(ang[0]),
        math.radians(0.25),
        r.astype(np.float32),
        0.1,
        30.0,
        MOUNT,
        np.full(n, 0.3, np.float32),
    )


def stall(x0: float) -> np.ndarray:
    return np.array([[x0, 1.5], [x0 + 2.7, 1.5], [x0 + 2.7, 7.0], [x0, 7.0]])


def test_laser_occupancy_and_vehicle_points():
    rng = np.random.default_rng(0)
    ins = LrfInspector(InspectionConfig())
    for x in np.arange(-1.0, 9.0, 0.05):
        ins.add(scan_at(float(x), rng), Pose2(float(x), 0.0, 0.0))
    occupied, empty, unseen = stall(1.55), stall(4.5), stall(40.0)
    pts = ins.points_in(occupied)
    assert len(pts) > 200
    # the laser sees the vehicle's near face (y = y0) from the aisle
    assert abs(np.median(pts[:, 1]) - BOX[2]) < 0.03 and pts[:, 2].max() <= BOX[4] + 0.05
    res = ins.occupancy([occupied, empty, unseen])
    assert res[0][0] is True and res[1][0] is False and res[2] == (None, 0.0)
    assert laser_only(res)[2] == (False, 0.0)


def test_a_neighbours_flank_over_the_line_does_not_occupy_a_spot():
    """The vehicle (x 2.0–3.8) sticks 0.5 m over the line into the stall beside it (x 3.3–6.0): its flank
    is a sliver of object points in that stall, not a vehicle of its own."""
    rng = np.random.default_rng(1)
    ins = LrfInspector(InspectionConfig())
    for x in np.arange(-1.0, 9.0, 0.05):
        ins.add(scan_at(float(x), rng), Pose2(float(x), 0.0, 0.0))
    own, beside = stall(1.55), stall(3.3)
    entrance = lambda poly: poly[:2]  # noqa: E731  (the aisle side, y = 1.5)
    assert len(ins.points_in(beside, entrance=entrance(beside))) >= InspectionConfig().min_points
    res = ins.occupancy([own, beside], [entrance(own), entrance(beside)])
    assert res[0][0] is True and res[1][0] is False


def test_points_follow_the_pose():
    rng = np.random.default_rng(1)
    a, b = LrfInspector(), LrfInspector()
    shift = Pose2(0.5, -0.2, 0.0)
    for x in np.arange(1.5, 4.5, 0.05):
        s = scan_at(float(x), rng)
        a.add(s, Pose2(float(x), 0.0, 0.0))
        b.add(s, shift.compose(Pose2(float(x), 0.0, 0.0)))
    pa, pb = a.object_points(), b.object_points()
    assert (
        abs(pb[:, 0].mean() - pa[:, 0].mean() - 0.5) < 0.02
        and abs(pb[:, 1].mean() - pa[:, 1].mean() + 0.2) < 0.02
    )


def test_fuse_weighs_the_sources_by_their_evidence():
    cam = [(True, 0.9), (False, 0.8), (True, 0.7), (True, 0.95), (False, 0.9)]
    laser = [(True, 0.8), (True, 0.9), (None, 0.0), (False, 0.6), (True, 0.9)]
    out = fuse(cam, laser)
    # agreement; a surer laser; the laser saw nothing; a surer camera; an even split goes to the laser
    assert [o for o, _ in out] == [True, True, True, True, True]
    assert out[0][1] > 0.9 and out[2][1] == 0.7
    # log-odds: logit(0.2) + logit(0.9) = log(9 / 4); logit(0.95) + logit(0.4) = log(19 * 2 / 3)
    assert out[1][1] == pytest.approx(9 / 13) and out[3][1] == pytest.approx(38 / 41)
    assert out[4][1] == pytest.approx(0.5)


def test_a_kerb_or_a_wall_behind_a_stall_does_not_occupy_it():
    """Object points of a 0.15 m kerb across the stall's entrance, and of a 1.8 m wall along its back
    (0.5 m inside the mapped polygon), are no vehicle: the kerb is too low, the wall stands at the back."""
    ins = LrfInspector(InspectionConfig())
    x = np.arange(0.0, 2.7, 0.02)
    kerb = np.column_stack((x, np.full_like(x, 1.6), np.full_like(x, 0.16)))
    wall = np.array([[a, 6.5, z] for a in x for z in np.arange(0.2, 1.8, 0.1)])
    ground = np.array([[a, b] for a in np.arange(0.3, 2.4, 0.25) for b in np.arange(1.8, 6.7, 0.25)])
    spot, ent = stall(0.0), stall(0.0)[:2]
    for pts in (kerb, wall):
        ins = LrfInspector.from_points(pts, ground)
        assert len(ins.points_in(spot, entrance=ent)) >= InspectionConfig().min_points
        assert ins.occupancy([spot], [ent])[0][0] is False
    # a car's face at the same place as the kerb, but car-high, is a vehicle
    face = np.array([[a, 1.6, z] for a in x for z in np.arange(0.2, 1.4, 0.1)])
    assert LrfInspector.from_points(face, ground).occupancy([spot], [ent])[0][0] is True


def _lot_scan(x: float, rng) -> LaserScan:
    """One vertical scan from base_link at (x, 0, yaw 0) over a row of painted stalls on the left:
    separators x = 0, 2.7, …, 10.8 from y = 3 to 8.5 and an end line at y = 8.5. Intensity falls as
    range^-1.5 (paint 2.5× asphalt), with 6 % noise."""
    ang, d, o, t = _beams(x)
    n = len(ang)
    t[t > 30] = np.nan
    p = o + d * np.nan_to_num(t)[:, None]
    seps = np.arange(0.0, 10.81, 2.7)
    on_sep = (
        (np.abs(p[:, 0][:, None] - seps[None, :]) <= 0.06).any(axis=1) & (p[:, 1] >= 3.0) & (p[:, 1] <= 8.5)
    )
    on_end = (np.abs(p[:, 1] - 8.5) <= 0.06) & (p[:, 0] >= -0.06) & (p[:, 0] <= 10.86)
    inten = np.where(on_sep | on_end, 2.5, 1.0) * 0.2 * (1.3 / np.nan_to_num(t, nan=1.0)) ** 1.5
    inten = inten * (1 + rng.normal(0, 0.06, n))
    r = t + rng.normal(0, 0.01, n)
    return LaserScan(
        0.0,
        "lrf",
        float(ang[0]),
        math.radians(0.25),
        r.astype(np.float32),
        0.1,
        30.0,
        MOUNT,
        inten.astype(np.float32),
    )


def test_laser_only_markings_and_spots():
    """The guideline map: driving past the row at 1.5 m/s and 40 Hz (3.75 cm between scans), the paint
    returns alone give the five separators and the end line, and the spot detector the four stalls."""
    from mapping.spots import detect_spots

    rng = np.random.default_rng(5)
    ins = LrfInspector(InspectionConfig())
    for x in np.arange(-3.0, 14.0, 0.0375):
        ins.add(_lot_scan(float(x), rng), Pose2(float(x), 0.0, 0.0))
    segs = ins.marking_segments()
    seps = [s for s in segs if abs(s.p0[0] - s.p1[0]) < 0.1 and s.length > 4.0]
    assert sorted(round((s.p0[0] + s.p1[0]) / 2 / 2.7) for s in seps) == [0, 1, 2, 3, 4]
    for s in seps:
        assert abs((s.p0[0] + s.p1[0]) / 2 - 2.7 * round((s.p0[0] + s.p1[0]) / 2 / 2.7)) < 0.05
        # the far ends (8.5 m to the side, beams ~0.2 m apart on the ground there) may stop short
        assert abs(min(s.p0[1], s.p1[1]) - 3.0) < 0.2 and abs(max(s.p0[1], s.p1[1]) - 8.5) < 0.4
    # (a robot driving dead straight puts every scan's beams on the same ground points: the end line is
    # sampled at the one beam that lands in its 0.12 m, 5 cm off its centre)
    assert any(abs(s.p0[1] - 8.5) < 0.08 and abs(s.p1[1] - 8.5) < 0.08 and s.length > 9.0 for s in segs)
    spots = detect_spots(segs)
    assert len(spots) == 4 and all(s.type == "perpendicular" for s in spots)
    # saved and restored (what `spr patrol --reinspect` reads)
    back = LrfInspector.from_points(ins.object_points(), ins.ground_cells(), markings=ins.markings_array())
    assert np.allclose(back.markings_array(), ins.markings_array())
