"""Vehicle footprints from synthetic depth images and masks ray-cast against known boxes."""

import numpy as np
import pytest

from perception.camera import camera_extrinsics, depth_to_points, pixel_rays
from perception.geometry import CameraIntrinsics, Mount, wrap_angle
from perception.types import Footprint, SegClass
from perception.vehicles import (
    VehicleConfig,
    cluster_points,
    detect_vehicles_mono,
    detect_vehicles_rgbd,
    fit_footprint,
    ground_height,
)

INTR = CameraIntrinsics.from_fov(320, 240, 90.0)
MOUNT = Mount(x=0.95, y=0.0, z=1.0, pitch=np.radians(20.0))


def _render(cars, intr=INTR, mount=MOUNT, pole=None, clearance=0.0):
    """Optical-axis depth [m] and a SegClass mask of boxes (cx, cy, length, width, yaw, height) from
    ``clearance`` [m] above the ground plane up, plus an optional pole (x, y, radius, height) labelled
    OTHER."""
    vs, us = np.mgrid[0 : intr.height, 0 : intr.width]
    uv = np.column_stack((us.ravel(), vs.ravel())).astype(float)
    rays = pixel_rays(uv, intr)  # optical (xn, yn, 1): the ray parameter is the optical depth
    r_opt, _ = camera_extrinsics(mount)
    d = rays @ r_opt
    o = mount.translation
    t = np.full(len(d), np.inf)
    cls = np.full(len(d), SegClass.OTHER, dtype=np.uint8)
    with np.errstate(divide="ignore", invalid="ignore"):
        tg = np.where(d[:, 2] < -1e-12, -o[2] / d[:, 2], np.inf)
    t = np.where(tg < t, tg, t)
    cls[np.isfinite(tg)] = SegClass.GROUND
    for cx, cy, ln, wd, yaw, ht in cars:
        c, s = np.cos(yaw), np.sin(yaw)
        rot = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])  # base -> box frame
        ol = rot @ (o - np.array([cx, cy, 0.0]))
        dl = d @ rot.T
        lo, hi = np.array([-ln / 2, -wd / 2, clearance]), np.array([ln / 2, wd / 2, ht])
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (lo - ol) / dl, (hi - ol) / dl
        tmin = np.nanmax(np.minimum(t1, t2), axis=1)
        tmax = np.nanmin(np.maximum(t1, t2), axis=1)
        hit = (tmax >= tmin) & (tmin > 0) & (tmin < t)
        t = np.where(hit, tmin, t)
        cls[hit] = SegClass.VEHICLE
    if pole is not None:
        px, py, rad, ht = pole
        # vertical cylinder: solve |o_xy + s d_xy - p|^2 = rad^2
        oc = o[:2] - (px, py)
        a = (d[:, :2] ** 2).sum(1)
        b = 2 * (d[:, :2] @ oc)
        cc = oc @ oc - rad**2
        disc = b * b - 4 * a * cc
        s = np.where(disc >= 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), np.inf)
        z = o[2] + s * d[:, 2]
        hit = (disc >= 0) & (s > 0) & (s < t) & (z >= 0) & (z <= ht)
        t = np.where(hit, s, t)
        cls[hit] = SegClass.OTHER
    depth = np.where(np.isfinite(t), t, np.nan).reshape(intr.height, intr.width)
    return depth, cls.reshape(intr.height, intr.width)


def _match(fps, car):
    assert fps, "no detection"
    d = [np.hypot(f.center[0] - car[0], f.center[1] - car[1]) for f in fps]
    return fps[int(np.argmin(d))], min(d)


def _heading_err(f: Footprint, yaw: float) -> float:
    e = abs(wrap_angle(f.yaw - yaw))
    return min(e, np.pi - e)


@pytest.mark.parametrize(
    "car, tol",
    [
        ((6.0, 2.2, 4.5, 1.8, np.radians(30.0), 1.5), 0.2),
        # its far end is outside the 90° view: completed with the 4.6 m prior, 0.4 m longer than the car
        ((5.5, -1.8, 4.2, 1.75, np.radians(-60.0), 1.45), 0.25),
        ((7.5, 0.5, 4.8, 1.9, np.radians(75.0), 1.6), 0.2),
    ],
)
def test_rgbd_footprint_within_20cm_and_5deg(car, tol):
    depth, _ = _render([car], pole=(4.0, -1.0, 0.1, 4.0))
    rng = np.random.default_rng(0)
    depth = depth * (1.0 + rng.normal(0.0, 0.005, depth.shape))  # ~0.5 % range noise
    fps = detect_vehicles_rgbd(depth, INTR, MOUNT)
    assert len(fps) == 1  # the pole is too small to be a vehicle
    f, err = _match(fps, car)
    assert err < tol
    assert np.degrees(_heading_err(f, car[4])) < 5.0
    assert f.length == pytest.approx(car[2], abs=0.3) or f.length == pytest.approx(
        VehicleConfig().prior_length
    )
    assert f.width == pytest.approx(car[3], abs=0.3)
    assert 0.0 < f.confidence <= 1.0


def test_rgbd_two_cars_are_separate_clusters():
    cars = [(6.0, 2.5, 4.5, 1.8, 0.3, 1.5), (6.0, -2.2, 4.5, 1.8, -0.7, 1.5)]
    depth, _ = _render(cars)
    fps = detect_vehicles_rgbd(depth, INTR, MOUNT)
    assert len(fps) == 2
    for car in cars:
        assert _match(fps, car)[1] < 0.25


def test_rgbd_vehicle_mask_restricts_points():
    car = (6.0, 2.2, 4.5, 1.8, 0.5, 1.5)
    depth, mask = _render([car])
    assert len(detect_vehicles_rgbd(depth, INTR, MOUNT, vehicle_mask=mask)) == 1
    assert detect_vehicles_rgbd(depth, INTR, MOUNT, vehicle_mask=np.zeros_like(mask, dtype=bool)) == []


@pytest.mark.parametrize(
    "depth",
    [np.zeros((0, 0)), np.full((240, 320), np.nan), np.zeros((240, 320)), np.full((240, 320), np.inf)],
    ids=["empty", "nan", "zero", "inf"],
)
def test_rgbd_invalid_depth_gives_no_detections(depth):
    assert detect_vehicles_rgbd(depth, INTR, MOUNT) == []


def test_rgbd_ground_only_gives_no_detections_even_with_pitch_error():
    depth, _ = _render([])
    wrong = Mount(x=MOUNT.x, y=0.0, z=MOUNT.z, pitch=MOUNT.pitch + np.radians(1.0))
    assert detect_vehicles_rgbd(depth, INTR, wrong) == []
    pts = depth_to_points(depth, INTR, wrong, stride=4)
    pts = pts[np.hypot(pts[:, 0], pts[:, 1]) < 12.0]
    # the fitted plane absorbs the 1° error; z = 0 would put far ground 0.2 m high
    assert np.abs(ground_height(pts)).max() < 0.02
    assert np.abs(ground_height(pts, VehicleConfig(fit_ground=False))).max() > 0.15


@pytest.mark.parametrize(
    "car",
    [(6.0, 2.2, 4.5, 1.8, np.radians(30.0), 1.5), (5.5, -1.8, 4.2, 1.75, np.radians(-60.0), 1.45)],
)
def test_mono_footprint_from_ground_contact(car):
    _, mask = _render([car])
    fps = detect_vehicles_mono(mask, INTR, MOUNT, VehicleConfig(contact_height=0.0))
    assert len(fps) == 1
    f, err = _match(fps, car)
    assert err < 0.25
    assert np.degrees(_heading_err(f, car[4])) < 5.0


def test_mono_mask_at_lower_resolution_uses_scaled_intrinsics():
    car = (6.0, 2.2, 4.5, 1.8, np.radians(30.0), 1.5)
    big = INTR.scaled(640, 480)
    _, mask = _render([car], intr=big)
    small = mask[::2, ::2]
    _f, err = _match(detect_vehicles_mono(small, big, MOUNT, VehicleConfig(contact_height=0.0)), car)
    assert err < 0.3


def test_mono_contact_height_matches_vehicle_clearance():
    # the twin's vehicles float 0.12 m above the ground: their lowest pixels are the body's bottom edge
    car = (6.0, 2.2, 4.5, 1.8, np.radians(30.0), 1.5)
    _, mask = _render([car], clearance=0.12)
    _f, err = _match(detect_vehicles_mono(mask, INTR, MOUNT, VehicleConfig(contact_height=0.12)), car)
    assert err < 0.25
    _, wrong = _match(detect_vehicles_mono(mask, INTR, MOUNT, VehicleConfig(contact_height=0.0)), car)
    assert wrong > err + 0.3


def test_mono_occluded_columns_are_not_contacts():
    # a bollard in front of the car hides part of its bottom edge (labelled OTHER below the car's
    # pixels); those columns must not become contacts, and the rest still gives the car
    car = (6.0, 0.0, 4.5, 1.8, np.radians(80.0), 1.5)
    _, mask = _render([car], pole=(3.0, 0.0, 0.2, 0.6))
    _, free = _render([car])
    assert (mask != free).any()
    f, err = _match(detect_vehicles_mono(mask, INTR, MOUNT, VehicleConfig(contact_height=0.0)), car)
    assert err < 0.25
    assert np.degrees(_heading_err(f, car[4])) < 5.0


def test_fit_footprint_completes_a_single_face_away_from_sensor():
    # only the near long side of a car at y = 3 is seen (a line of points at y = 2.1)
    xy = np.column_stack((np.linspace(3.0, 7.5, 100), np.full(100, 2.1)))
    f = fit_footprint(xy, (0.0, 0.0))
    assert f.length == pytest.approx(4.5, abs=0.01)
    assert f.width == pytest.approx(VehicleConfig().prior_width)
    assert f.center[1] > 2.1  # extended away from the sensor
    assert f.confidence < 0.7
    assert fit_footprint(xy[:5], (0.0, 0.0)) is None


def test_cluster_points_is_input_order_independent():
    rng = np.random.default_rng(1)
    a = rng.normal((0, 0), 0.3, (200, 2))
    b = rng.normal((5, 5), 0.3, (200, 2))
    xy = np.vstack((a, b))
    params = VehicleConfig(gap=0.4)
    groups = cluster_points(xy, params)
    assert sorted(len(g) for g in groups) == [200, 200]
    perm = rng.permutation(len(xy))
    groups2 = cluster_points(xy[perm], params)
    assert sorted(sorted(perm[g].tolist()) for g in groups2) == sorted(sorted(g.tolist()) for g in groups)


def test_fit_footprint_completes_an_end_on_car_from_its_near_face_through_range_noise():
    # A car 7 m ahead, nose to the sensor: its front face (1.8 m wide) and what shows of the bonnet and
    # cabin up to 1.9 m behind it; D455-like range noise σ = 0.2 m along the line of sight.
    rng = np.random.default_rng(3)
    face = np.column_stack((np.full(400, 4.65), rng.uniform(-0.9, 0.9, 400)))
    top = np.column_stack((rng.uniform(4.65, 6.55, 300), rng.uniform(-0.9, 0.9, 300)))
    xy = np.vstack((face, top))
    xy[:, 0] += rng.normal(0.0, 0.2, len(xy))
    f = fit_footprint(xy, (0.0, 0.0))
    assert f.length == pytest.approx(VehicleConfig().prior_length) and f.confidence < 0.7
    assert abs(f.center[0] - (4.65 + 2.3)) < 0.1 and abs(f.center[1]) < 0.05  # the near face stays put
    assert abs(f.yaw) < np.radians(3.0)
    # cut by the image's edge, the short side may be a cut one: not completed (a side never seen still is)
    cut = fit_footprint(xy, (0.0, 0.0), complete=False)
    assert 1.5 < cut.length < 2.6 and abs(cut.center[0] - 4.65) < 1.3
    face_only = fit_footprint(
        np.column_stack((np.linspace(3.0, 7.5, 100), np.full(100, 2.1))), (0.0, 0.0), complete=False
    )
    assert face_only.width == pytest.approx(VehicleConfig().prior_width)
    # what shows of a car parked nose to nose behind it, 1 m further, smeared into the same cluster: a
    # 6.9 m deep "vehicle" is two, and the box is cut to the near one
    behind = np.column_stack((rng.uniform(7.55, 11.5, 300), rng.uniform(-0.9, 0.9, 300)))
    behind[:, 0] += rng.normal(0.0, 0.2, len(behind))
    g = fit_footprint(np.vstack((xy, behind)), (0.0, 0.0))
    assert g.length == pytest.approx(VehicleConfig().prior_length)
    assert abs(g.center[0] - (4.65 + 2.3)) < 0.1


# ------------------------------------------------------------- the fast paths against plain references


def _plain_box_angle(xy, d0=0.02):
    """The L-shape search written plainly: every candidate scored in float64, np.argmax."""
    xy = xy - xy.mean(axis=0)

    def score(th):
        c, s = np.cos(th), np.sin(th)
        p1, p2 = xy @ np.vstack((c, s)), xy @ np.vstack((-s, c))
        d1 = np.minimum(p1 - p1.min(axis=0), p1.max(axis=0) - p1)
        d2 = np.minimum(p2 - p2.min(axis=0), p2.max(axis=0) - p2)
        return (1.0 / np.maximum(np.minimum(d1, d2), d0)).sum(axis=0)

    import cv2

    ang = np.radians(cv2.minAreaRect(xy.astype(np.float32))[2]) % (np.pi / 2)
    coarse = np.concatenate((np.radians(np.arange(0.0, 90.0, 1.0)), [ang]))
    best = coarse[int(np.argmax(score(coarse)))]
    fine = best + np.radians(np.arange(-1.0, 1.05, 0.1))
    return float(fine[int(np.argmax(score(fine)))] % (np.pi / 2))


def _l_shapes(rng, n_clouds):
    """Noisy two-face outlines of car-sized boxes at random poses, with interior points in some."""
    for _ in range(n_clouds):
        n = int(rng.integers(25, 4000))
        ln, wd, yaw = rng.uniform(1.0, 5.0), rng.uniform(0.5, 2.0), rng.uniform(0.0, np.pi)
        t = rng.uniform(-0.5, 0.5, (n, 2)) * [ln, wd]
        face = rng.random(n) < 0.5
        solid = rng.random() < 0.3
        if not solid:
            t[face, 0] = -ln / 2 + rng.normal(0.0, 0.03, face.sum())
            t[~face, 1] = -wd / 2 + rng.normal(0.0, 0.03, (~face).sum())
        c, s = np.cos(yaw), np.sin(yaw)
        yield t @ np.array([[c, s], [-s, c]]) + rng.uniform(-8.0, 8.0, 2)


def test_box_angle_is_the_plain_float64_search():
    # the float32 screen with a float64 re-score of the near-best angles picks what scoring every
    # angle in float64 picks, bit for bit (also on an exactly symmetric square: ties go to the first)
    from perception.vehicles import _box_angle

    rng = np.random.default_rng(7)
    clouds = list(_l_shapes(rng, 120))
    g = np.linspace(-1.0, 1.0, 21)
    clouds.append(np.column_stack([a.ravel() for a in np.meshgrid(g, g)]))
    for xy in clouds:
        assert _box_angle(xy) == _plain_box_angle(xy)


def test_ground_height_is_the_least_squares_plane():
    rng = np.random.default_rng(3)
    n = 5000
    xy = np.column_stack((rng.uniform(1.0, 9.0, n), rng.uniform(-6.0, 6.0, n)))
    z = 0.02 * xy[:, 0] - 0.01 * xy[:, 1] + 0.03 + rng.normal(0.0, 0.01, n)
    z[:600] += rng.uniform(0.3, 2.0, 600)  # objects
    pts = np.column_stack((xy, z))
    cand = pts[np.abs(z) < 0.15]
    for _ in range(3):  # the same three refits, with an SVD solve
        a = np.column_stack((cand[:, 0], cand[:, 1], np.ones(len(cand))))
        coef = np.linalg.lstsq(a, cand[:, 2], rcond=None)[0]
        cand = cand[np.abs(a @ coef - cand[:, 2]) < 0.05]
    ref = z - (coef[0] * pts[:, 0] + coef[1] * pts[:, 1] + coef[2])
    np.testing.assert_allclose(ground_height(pts), ref, rtol=0.0, atol=1e-12)
    # points on a line (no plane through them): the SVD solve's minimum-norm plane
    line = np.column_stack((np.linspace(1, 5, 100), np.zeros(100), np.full(100, 0.05)))
    np.testing.assert_allclose(ground_height(line), 0.0, atol=1e-12)
