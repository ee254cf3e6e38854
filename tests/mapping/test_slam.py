"""LidarSlam on synthetic 2D scans of a synthetic parking lot, ray-cast here in numpy.

The registration benchmark quoted in ``mapping/slam.py`` is ``python tests/mapping/test_slam.py``
(not a test: it times the back-ends)."""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass

import numpy as np
import pytest

from mapping.slam import (
    LidarSlam,
    SlamConfig,
    make_registrar,
    scan_information,
    scan_points,
    voxel_downsample,
)
from perception.geometry import Mount, Pose2, wrap_angle

LIDAR = Mount(0.6, 0.0, 1.08)
N_BEAMS, RANGE_MAX = 720, 30.0
ANGLE_MIN, ANGLE_INC = -np.pi, 2 * np.pi / N_BEAMS


@dataclass(frozen=True)
class World:
    segments: np.ndarray  # (S, 4) x0, y0, x1, y1 [m]
    circles: np.ndarray  # (C, 3) x, y, r [m]


def box(cx, cy, yaw, length, width) -> list[tuple[float, float, float, float]]:
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = length / 2, width / 2
    local = ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw))
    corners = [(cx + c * a - s * b, cy + s * a + c * b) for a, b in local]
    return [(*corners[i], *corners[(i + 1) % 4]) for i in range(4)]


def parking_lot(rng: np.random.Generator) -> World:
    """40 × 30 m lot: boundary walls (with gaps), two rows of perpendicular cars (boxes), light poles."""
    segs = [
        (-20, -15, 5, -15),
        (9, -15, 20, -15),
        (20, -15, 20, 15),
        (20, 15, -6, 15),
        (-10, 15, -20, 15),
        (-20, 15, -20, -15),
        (-20, 4, -17, 4),
    ]
    for row_y, facing in ((3.0, np.pi / 2), (-3.0, -np.pi / 2)):
        for x in np.arange(-12.0, 12.1, 2.6):
            if rng.random() < 0.7:
                cx, cy = x + rng.normal(0, 0.1), row_y + rng.normal(0, 0.15)
                segs += box(cx, cy, facing + rng.normal(0, 0.04), 4.6, 1.9)
    circles = [(x, y, 0.15) for x in (-18.0, -6.0, 6.0, 18.0) for y in (-12.0, 12.0)] + [(0.0, 0.0, 0.3)]
    return World(np.array(segs, float), np.array(circles, float))


def one_wall() -> World:
    return World(np.array([(-50.0, 3.0, 50.0, 3.0)]), np.zeros((0, 3)))


def raycast(world: World, pose: Pose2, rng: np.random.Generator, noise=0.01, dropout=0.01) -> np.ndarray:
    """Ranges [m] (inf = no return) of the horizontal LiDAR at ``LIDAR`` on the robot at ``pose``."""
    o = pose.transform_points([[LIDAR.x, LIDAR.y]])[0]
    a = pose.yaw + LIDAR.yaw + ANGLE_MIN + ANGLE_INC * np.arange(N_BEAMS)
    d = np.column_stack((np.cos(a), np.sin(a)))
    best = np.full(N_BEAMS, np.inf)
    if len(world.segments):
        p0, e = world.segments[:, :2], world.segments[:, 2:] - world.segments[:, :2]
        w = p0 - o  # (S, 2)
        den = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]  # cross(d, e)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (w[None, :, 0] * e[None, :, 1] - w[None, :, 1] * e[None, :, 0]) / den
            u = (w[None, :, 0] * d[:, None, 1] - w[None, :, 1] * d[:, None, 0]) / den
        t = np.where((np.abs(den) > 1e-12) & (t > 0) & (u >= 0) & (u <= 1), t, np.inf)
        best = np.minimum(best, t.min(axis=1))
    if len(world.circles):
        m = world.circles[:, :2] - o
        b = d @ m.T  # (B, C)
        disc = b**2 - (np.sum(m**2, axis=1) - world.circles[:, 2] ** 2)[None, :]
        t = np.where(disc >= 0, b - np.sqrt(np.maximum(disc, 0)), np.inf)
        best = np.minimum(best, np.where(t > 0, t, np.inf).min(axis=1))
    r = best + rng.normal(0.0, noise, N_BEAMS)
    r[(rng.random(N_BEAMS) < dropout) | (best > RANGE_MAX)] = np.inf
    return r


def loop_path(laps: float = 1.3, step: float = 0.3) -> np.ndarray:
    """Poses (N, 3) every ``step`` [m] along a rounded rectangle x∈[-15, 15], y∈[-8.5, 8.5] with 3 m corner
    radius, driven counter-clockwise from (-12, -8.5)."""
    hx, hy, rc = 15.0, 8.5, 3.0
    centres = ((hx - rc, -hy + rc), (hx - rc, hy - rc), (-hx + rc, hy - rc), (-hx + rc, -hy + rc))
    pts = []
    for k, (cx, cy) in enumerate(centres):
        a0 = -np.pi / 2 + k * np.pi / 2
        start = np.array(centres[k - 1]) + rc * np.array([np.cos(a0), np.sin(a0)])  # end of the previous arc
        end = np.array((cx, cy)) + rc * np.array([np.cos(a0), np.sin(a0)])
        pts += list(np.linspace(start, end, 200, endpoint=False))  # straight edge
        arc = np.linspace(a0, a0 + np.pi / 2, 60, endpoint=False)
        pts += list(np.column_stack((cx + rc * np.cos(arc), cy + rc * np.sin(arc))))
    closed = np.vstack((pts, pts[:1]))
    s = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(closed, axis=0).T))))
    q = np.arange(0.0, laps * s[-1], step) % s[-1]
    x, y = np.interp(q, s, closed[:, 0]), np.interp(q, s, closed[:, 1])
    heading = np.diff(closed, axis=0)
    yaw = np.interp(q, s[:-1], np.unwrap(np.arctan2(heading[:, 1], heading[:, 0])))
    return np.column_stack((x, y, wrap_angle(yaw)))


def scan(world: World, pose: Pose2, rng: np.random.Generator) -> np.ndarray:
    """Ray-cast scan of ``world`` from ``pose`` as (N, 2) points in base_link."""
    return scan_points(raycast(world, pose, rng), ANGLE_MIN, ANGLE_INC, 0.1, RANGE_MAX, LIDAR)


def drifting_odometry(truth: np.ndarray, rng: np.random.Generator) -> list[Pose2]:
    """Odometry from true increments with 2 % scale error, 0.004 rad/m heading drift and noise."""
    odo = [Pose2(*truth[0])]
    for a, b in itertools.pairwise(truth):
        d = Pose2(*a).inverse().compose(Pose2(*b))
        dist = np.hypot(d.x, d.y)
        noisy = Pose2(
            d.x * 1.02 + rng.normal(0, 0.005),
            d.y + rng.normal(0, 0.005),
            d.yaw + 0.004 * dist + rng.normal(0, 0.002),
        )
        odo.append(odo[-1].compose(noisy))
    return odo


def ate(est: list[Pose2], ref: np.ndarray) -> float:
    e = np.array([[p.x, p.y] for p in est]) - ref[:, :2]
    return float(np.sqrt(np.mean(np.sum(e**2, axis=1))))


@pytest.fixture(scope="module")
def run():
    rng = np.random.default_rng(3)
    world = parking_lot(rng)
    truth = loop_path()
    odom = drifting_odometry(truth, rng)
    slam = LidarSlam(SlamConfig(), initial_pose=Pose2(*truth[0]))
    steps = []
    for i, (p, o) in enumerate(zip(truth, odom)):
        steps.append(slam.update(scan(world, Pose2(*p), rng), o, stamp=0.2 * i))
    return world, truth, odom, slam, steps


def test_slam_ate_on_a_loop_with_drifting_odometry(run):
    _, truth, odom, slam, steps = run
    kf = slam.keyframe_trajectory()
    idx = np.array([round(t / 0.2) for t, _ in kf])
    ate_slam = ate([p for _, p in kf], truth[idx])
    ate_odom = ate([odom[i] for i in idx], truth[idx])
    ate_online = ate([s.pose for s in steps], truth)
    yaw_err = np.degrees(np.abs(wrap_angle(np.array([p.yaw for _, p in kf]) - truth[idx, 2]))).max()
    print(
        f"\nSLAM keyframe ATE {ate_slam:.3f} m (online {ate_online:.3f} m), odometry {ate_odom:.3f} m, "
        f"{len(kf)} keyframes, {len(slam.loop_closures)} loop closures, max yaw err {yaw_err:.2f} deg, "
        f"{slam.degenerate_count} degenerate, {slam.rejected_count} rejected"
    )
    assert ate_slam <= 0.10
    assert ate_slam * 5.0 <= ate_odom
    assert ate_online <= 0.15
    assert sum(s.registered for s in steps) >= 0.95 * (len(steps) - 1)


def test_a_loop_closure_happens_and_is_right(run):
    _, truth, _, slam, _ = run
    assert slam.loop_closures, "no loop closure on a 1.3-lap loop"
    stamps = [t for t, _ in slam.keyframe_trajectory()]
    for lc in slam.loop_closures:
        a, b = (Pose2(*truth[round(stamps[k] / 0.2)]) for k in (lc.older, lc.newer))
        true_rel = a.inverse().compose(b)
        assert np.hypot(true_rel.x - lc.relative.x, true_rel.y - lc.relative.y) < 0.1
        assert abs(wrap_angle(true_rel.yaw - lc.relative.yaw)) < 0.02
        assert lc.newer - lc.older > 10


def test_same_scans_same_result():
    rng = np.random.default_rng(8)
    world, truth = parking_lot(rng), loop_path()[:40]
    odom = drifting_odometry(truth, rng)
    scans = [scan(world, Pose2(*p), rng) for p in truth]
    runs = []
    for _ in range(2):
        slam = LidarSlam(SlamConfig(), initial_pose=Pose2(*truth[0]))
        runs.append([slam.update(p, o, 0.2 * i).pose for i, (p, o) in enumerate(zip(scans, odom))])
    assert runs[0] == runs[1]


def test_degenerate_scan_falls_back_to_odometry(run):
    world, truth, _, _, _ = run
    rng = np.random.default_rng(5)
    slam = LidarSlam(SlamConfig(), initial_pose=Pose2(*truth[0]))
    p0 = Pose2(*truth[0])
    slam.update(scan(world, p0, rng), p0, 0.0)
    # Next scan sees a single long wall only; the odometry says the robot moved 0.4 m forward.
    p1 = p0.compose(Pose2(0.4, 0.0, 0.0))
    odo = p0.compose(Pose2(0.43, 0.01, 0.002))
    step = slam.update(scan(one_wall(), p1, rng), odo, 0.2)
    assert step.degenerate and not step.registered and not step.keyframe
    assert slam.pose() == odo  # the first pose was the odometry's too
    # too few points (an open lot: a single pole) is degenerate as well
    pole = World(np.zeros((0, 4)), np.array([[p1.x + 3.0, p1.y, 0.2]]))
    step = slam.update(scan(pole, p1, rng), odo, 0.4)
    assert step.degenerate and slam.degenerate_count == 2


def test_loop_closure_repairs_the_drift_of_a_blind_stretch():
    """80 scans (24 m) see one wall only: SLAM coasts on the drifting odometry, tracks again in a slightly
    rotated frame afterwards, and the loop closure at the start pulls the pose graph back."""
    rng = np.random.default_rng(3)
    world, truth = parking_lot(rng), loop_path()
    odom = drifting_odometry(truth, rng)
    wall = World(np.array([(-60.0, -9.5, 60.0, -9.5)]), np.zeros((0, 3)))
    scans = [scan(wall if 120 <= i < 200 else world, Pose2(*p), rng) for i, p in enumerate(truth)]
    result = {}
    for name, cfg in (("loops", SlamConfig()), ("no loops", SlamConfig(loop_radius=1e-3))):
        slam = LidarSlam(cfg, initial_pose=Pose2(*truth[0]))
        steps = [slam.update(p, o, 0.2 * i) for i, (p, o) in enumerate(zip(scans, odom))]
        kf = slam.keyframe_trajectory()
        idx = np.array([round(t / 0.2) for t, _ in kf])
        result[name] = (ate([p for _, p in kf], truth[idx]), slam, steps)
    (ate_loop, slam, steps), (ate_open, _, _) = result["loops"], result["no loops"]
    print(f"\nblind stretch: keyframe ATE {ate_loop:.3f} m with loop closures, {ate_open:.3f} m without")
    assert slam.degenerate_count == 80 and all(s.degenerate for s in steps[120:200])
    for i in range(121, 200):  # coasting: the SLAM pose moves exactly as the odometry does
        d_slam = steps[i - 1].pose.inverse().compose(steps[i].pose).as_array()
        np.testing.assert_allclose(d_slam, odom[i - 1].inverse().compose(odom[i]).as_array(), atol=1e-9)
    drift = [np.hypot(s.pose.x - t[0], s.pose.y - t[1]) for s, t in zip(steps[120:200], truth[120:200])]
    assert drift[-1] > 0.3  # the stretch really drifted (odometry only) ...
    assert ate_loop <= 0.10 and ate_open >= 5 * ate_loop  # ... and the graph repaired it


def test_scan_information_sees_corridors_and_single_walls():
    rng = np.random.default_rng(2)
    origin = Pose2(0.0, 0.0, 0.3)
    corridor = World(np.array([(-60.0, 2.0, 60.0, 2.0), (-60.0, -2.0, 60.0, -2.0)]), np.zeros((0, 3)))

    def info(w):
        return scan_information(voxel_downsample(scan(w, origin, rng), 0.1))

    lot_ev, _ = info(parking_lot(rng))
    for w in (one_wall(), corridor):
        ev, vec = info(w)
        assert ev < 0.05 * lot_ev
        assert abs(vec[0]) > 0.9  # the weak direction is x, along the walls (sensor frame ~ base frame)
    assert lot_ev > SlamConfig().min_information


def test_scan_points_apply_the_mount():
    m = Mount(0.5, 0.1, 1.0, yaw=np.pi / 2)
    pts = scan_points([2.0, np.inf, 0.01, 3.0], 0.0, np.pi / 2, 0.1, 30.0, m)
    np.testing.assert_allclose(pts, [[0.5, 2.1], [0.5 + 3.0, 0.1]], atol=1e-12)  # beam 3: right = base +x


def test_update_scan_reads_a_laser_scan_like_object():
    @dataclass(frozen=True)
    class Scan:  # the fields of robot.hal.LaserScan (mapping may not import robot)
        stamp: float
        ranges: np.ndarray
        angle_min: float = ANGLE_MIN
        angle_increment: float = ANGLE_INC
        range_min: float = 0.1
        range_max: float = RANGE_MAX
        mount: Mount = LIDAR

    rng = np.random.default_rng(4)
    world, p0 = parking_lot(rng), Pose2(-12.0, -8.5, 0.0)
    slam = LidarSlam(SlamConfig(), initial_pose=p0)
    slam.update_scan(Scan(0.0, raycast(world, p0, rng)), Pose2())
    p1 = p0.compose(Pose2(0.3, 0.0, 0.02))
    step = slam.update_scan(Scan(0.2, raycast(world, p1, rng)), Pose2(0.35, 0.03, 0.0))  # odometry is off
    assert step.registered and not step.degenerate
    assert np.hypot(slam.pose().x - p1.x, slam.pose().y - p1.y) < 0.02
    assert abs(wrap_angle(slam.pose().yaw - p1.yaw)) < 0.005


def bench_registration(n_scans: int = 150) -> None:
    """Accuracy and per-scan time of each back-end registering scans to a local map seeded by odometry."""
    rng = np.random.default_rng(11)
    world, truth = parking_lot(rng), loop_path(laps=1.0)[:n_scans]
    odom = drifting_odometry(truth, rng)
    scans = [voxel_downsample(scan(world, Pose2(*p), rng), 0.1) for p in truth]
    for backend in ("small_gicp", "small_icp", "kiss_icp"):
        cfg = SlamConfig(backend=backend)
        errs, yerrs, times, t_target = [], [], [], []
        for i in range(8, n_scans):
            # local map: the 8 previous scans at their true poses; seed: odometry increment from scan i-1
            local = voxel_downsample(
                np.concatenate([Pose2(*truth[j]).transform_points(scans[j]) for j in range(i - 8, i)]), 0.1
            )
            seed = Pose2(*truth[i - 1]).compose(odom[i - 1].inverse().compose(odom[i]))
            reg = make_registrar(cfg)
            t0 = time.perf_counter()
            reg.set_target(local)
            t1 = time.perf_counter()
            est = reg.align(voxel_downsample(scans[i], cfg.source_voxel), seed)
            times.append(time.perf_counter() - t1)
            t_target.append(t1 - t0)
            errs.append(np.hypot(est.x - truth[i, 0], est.y - truth[i, 1]))
            yerrs.append(abs(wrap_angle(est.yaw - truth[i, 2])))
        print(
            f"{backend:12s} mean {np.mean(errs):.4f} m  max {np.max(errs):.4f} m  "
            f"yaw {np.degrees(np.mean(yerrs)):.3f} deg  align {1e3 * np.median(times):.2f} ms/scan (median), "
            f"target build {1e3 * np.median(t_target):.2f} ms"
        )


if __name__ == "__main__":
    bench_registration()
