"""Camera model and IPM: round trips, golden values from plain trigonometry, BEV warp of a rendered stripe."""

import numpy as np
import pytest

from perception.camera import (
    BevSpec,
    BevWarper,
    camera_extrinsics,
    depth_to_points,
    distortion_problem,
    ground_depth_map,
    ground_homography,
    pixel_rays,
    pixel_to_ground,
    project_points,
)
from perception.geometry import CameraIntrinsics, Mount

INTR = CameraIntrinsics.from_fov(640, 480, 90.0)
INTR_DIST = CameraIntrinsics.from_fov(640, 480, 90.0, dist=(-0.12, 0.03, 0.0015, -0.001, 0.0))
MOUNT = Mount(0.95, 0.0, 1.0, 0.0, np.radians(30.0), 0.0)
MOUNT_TILTED = Mount(0.95, 0.12, 1.05, np.radians(4.0), np.radians(27.0), np.radians(3.0))


def _pixels(rng, n=2000, v_min=120.0):
    return np.column_stack((rng.uniform(0, 639, n), rng.uniform(v_min, 479, n)))


@pytest.mark.parametrize("intr", [INTR, INTR_DIST], ids=["pinhole", "distorted"])
@pytest.mark.parametrize("mount", [MOUNT, MOUNT_TILTED], ids=["level", "pitch_roll_yaw"])
def test_pixel_ground_pixel_round_trip_within_0p1_px(intr, mount):
    uv = _pixels(np.random.default_rng(1))
    g = pixel_to_ground(uv, intr, mount)
    ok = np.isfinite(g).all(axis=1)
    assert ok.mean() > 0.95
    back = project_points(np.column_stack((g[ok], np.zeros(ok.sum()))), intr, mount)
    assert np.abs(back - uv[ok]).max() < 0.1


def test_ground_pixel_ground_round_trip():
    rng = np.random.default_rng(2)
    g = np.column_stack((rng.uniform(2.0, 9.0, 500), rng.uniform(-2.0, 2.0, 500)))
    uv = project_points(np.column_stack((g, np.zeros(len(g)))), INTR_DIST, MOUNT_TILTED)
    np.testing.assert_allclose(pixel_to_ground(uv, INTR_DIST, MOUNT_TILTED), g, atol=1e-6)


def test_golden_values_from_trigonometry():
    # principal ray pitched 30 deg down from 1.0 m: hits at 1/tan(30 deg) ahead of the camera
    c = [[INTR.cx, INTR.cy]]
    x_hit = 0.95 + 1.0 / np.tan(np.radians(30.0))
    np.testing.assert_allclose(pixel_to_ground(c, INTR, MOUNT), [[x_hit, 0.0]])
    # a camera yawed 90 deg looks left (+y)
    left = Mount(0.0, 0.0, 1.0, 0.0, np.radians(45.0), np.radians(90.0))
    np.testing.assert_allclose(pixel_to_ground(c, INTR, left), [[0.0, 1.0]], atol=1e-12)
    # a ground point 1 m to the left at the principal-ray distance lies fx * 1 / range px left of centre
    rng_ = 1.0 / np.sin(np.radians(30.0))
    uv = project_points([[0.95 + 1.0 / np.tan(np.radians(30.0)), 1.0, 0.0]], INTR, MOUNT)
    np.testing.assert_allclose(uv, [[INTR.cx - INTR.fx / rng_, INTR.cy]], atol=1e-9)
    # looking straight down, roll (about the view axis, applied first) turns the image on the ground:
    # the body's left axis points to (sin roll, cos roll), so a ray 0.5 left of centre lands there * 0.5
    th = np.radians(10.0)
    down = Mount(0.0, 0.0, 1.0, th, np.radians(90.0), 0.0)
    g = pixel_to_ground([[INTR.cx - 0.5 * INTR.fx, INTR.cy]], INTR, down)
    np.testing.assert_allclose(g, [[0.5 * np.sin(th), 0.5 * np.cos(th)]], atol=1e-12)


def test_above_horizon_and_behind_are_nan():
    assert np.isnan(pixel_to_ground([[320.0, 0.0]], INTR, Mount(0, 0, 1.0, 0, np.radians(10.0), 0))).all()
    assert np.isnan(project_points([[-1.0, 0.0, 0.0]], INTR, MOUNT)).all()
    assert pixel_to_ground(np.zeros((0, 2)), INTR, MOUNT).shape == (0, 2)


def test_ground_homography_matches_projection():
    rng = np.random.default_rng(3)
    g = np.column_stack((rng.uniform(1.5, 9.0, 200), rng.uniform(-4.0, 4.0, 200)))
    h = ground_homography(INTR, MOUNT_TILTED)
    q = np.column_stack((g, np.ones(len(g)))) @ h.T
    uv_h = q[:, :2] / q[:, 2:]
    uv_p = project_points(np.column_stack((g, np.zeros(len(g)))), INTR, MOUNT_TILTED)
    np.testing.assert_allclose(uv_h, uv_p, atol=1e-8)


def test_depth_to_points_recovers_ground_and_skips_invalid():
    intr = CameraIntrinsics.from_fov(64, 48, 90.0, dist=INTR_DIST.dist)
    vs, us = np.mgrid[0:48, 0:64]
    uv = np.column_stack((us.ravel(), vs.ravel())).astype(float)
    g = pixel_to_ground(uv, intr, MOUNT_TILTED)
    r_opt, t_opt = camera_extrinsics(MOUNT_TILTED)
    pts = np.column_stack((g, np.zeros(len(g))))
    depth = (pts @ r_opt.T + t_opt)[:, 2].reshape(48, 64)  # NaN above the horizon
    depth[40, 10] = 0.0
    out = depth_to_points(depth, intr, MOUNT_TILTED)
    n_valid = int((np.isfinite(depth) & (depth > 0)).sum())
    assert out.shape == (n_valid, 3)
    np.testing.assert_allclose(out[:, 2], 0.0, atol=1e-6)
    assert depth_to_points(depth, intr, MOUNT_TILTED, stride=4).shape[0] < n_valid / 10
    assert depth_to_points(np.zeros((0, 0)), intr, MOUNT).shape == (0, 3)
    assert depth_to_points(np.full((48, 64), np.nan), intr, MOUNT).shape == (0, 3)


def test_bev_index_pair_round_trip_and_golden():
    spec = BevSpec()
    assert spec.shape == (400, 500)
    np.testing.assert_allclose(spec.bev_to_base([[0, 0]]), [[9.0 - 0.01, 5.0 - 0.01]])
    np.testing.assert_allclose(spec.bev_to_base([[399, 499]]), [[1.0 + 0.01, -5.0 + 0.01]])
    rc = np.random.default_rng(4).uniform(0, 400, (100, 2))
    np.testing.assert_allclose(spec.base_to_bev(spec.bev_to_base(rc)), rc, atol=1e-9)
    with pytest.raises(ValueError):
        BevSpec(x_min=5.0, x_max=1.0)


def _render_stripe(intr, mount, y_c, half_w, x0, x1):
    """Ray-cast a camera image of a painted stripe (255) on empty ground (0), 3x3 supersampled."""
    vs, us = np.mgrid[0 : intr.height, 0 : intr.width]
    acc = np.zeros((intr.height, intr.width))
    for du in (-1 / 3, 0.0, 1 / 3):
        for dv in (-1 / 3, 0.0, 1 / 3):
            g = pixel_to_ground(np.column_stack((us.ravel() + du, vs.ravel() + dv)), intr, mount)
            inside = (np.abs(g[:, 1] - y_c) <= half_w) & (g[:, 0] >= x0) & (g[:, 0] <= x1)
            acc += inside.reshape(acc.shape)
    return np.where(acc >= 4.5, 255, 0).astype(np.uint8)


@pytest.mark.parametrize(
    "intr,mount,method",
    [(INTR, MOUNT, "perspective"), (INTR, MOUNT_TILTED, "remap"), (INTR_DIST, MOUNT_TILTED, "auto")],
    ids=["homography", "remap_tilted", "remap_distorted"],
)
def test_bev_warp_puts_stripe_at_the_right_metres(intr, mount, method):
    y_c, half_w = 0.8, 0.06
    img = _render_stripe(intr, mount, y_c, half_w, 2.0, 7.0)
    warper = BevWarper(intr, mount, BevSpec(), method=method)
    bev = warper.warp(img)
    assert bev.shape == (400, 500)
    rows, cols = np.nonzero(bev)
    xy = warper.bev_to_base(np.column_stack((rows, cols)))
    near = (xy[:, 0] > 2.2) & (xy[:, 0] < 6.0)
    assert abs(np.mean(xy[near, 1]) - y_c) < 0.02
    # stripe width per BEV row [m]
    widths = [np.count_nonzero(bev[r]) * 0.02 for r in np.unique(rows[near])]
    assert abs(np.median(widths) - 2 * half_w) <= 0.04
    assert 1.9 < xy[:, 0].min() < 2.1 and 6.9 < xy[:, 0].max() < 7.1
    # off-stripe ground stays empty
    assert np.all(np.abs(xy[:, 1] - y_c) < half_w + 0.05)


def test_warper_methods_agree_and_mark_view():
    rng = np.random.default_rng(5)
    img = (rng.random((480, 640)) > 0.97).astype(np.uint8) * 255
    a = BevWarper(INTR, MOUNT_TILTED, method="perspective")
    b = BevWarper(INTR, MOUNT_TILTED, method="remap")
    assert np.mean(a.warp(img) != b.warp(img)) < 0.01
    r2 = int(a.base_to_bev([[2.0, 0.0]])[0, 0])
    assert a.valid[r2, 250] and not a.valid[r2, 0]  # 2 m ahead: centre seen, 5 m left is not
    assert not a.valid[-1, 250]  # 1 m ahead is below the lower image edge
    with pytest.raises(ValueError):
        BevWarper(INTR_DIST, MOUNT, method="perspective")


@pytest.mark.parametrize("intr", [INTR, INTR_DIST], ids=["pinhole", "distorted"])
def test_ground_depth_map_is_the_depth_of_the_ground_points(intr):
    small = intr.scaled(64, 48)
    g = ground_depth_map(small, MOUNT_TILTED)
    assert g.shape == (48, 64) and g.dtype == np.float32
    vs, us = np.mgrid[0:48, 0:64]
    ground = pixel_to_ground(np.column_stack((us.ravel(), vs.ravel())).astype(float), small, MOUNT_TILTED)
    sky = np.isnan(ground[:, 0])
    assert sky.any() and not sky.all()
    assert np.isinf(g.ravel()[sky]).all()
    r_opt, t_opt = camera_extrinsics(MOUNT_TILTED)
    z = (np.column_stack((ground[~sky], np.zeros((~sky).sum()))) @ r_opt.T + t_opt)[:, 2]
    np.testing.assert_allclose(g.ravel()[~sky], z, rtol=1e-5)


def test_depth_to_points_with_the_cached_rays_is_the_per_call_computation():
    # the pixel grid and its rays are cached per (size, stride, intrinsics): the same points as
    # undistorting the valid pixels of each image anew, with and without distortion
    rng = np.random.default_rng(5)
    mount = Mount(x=0.9, y=0.2, z=1.1, roll=0.01, pitch=0.4, yaw=1.2)
    for intr in (
        CameraIntrinsics.from_fov(64, 48, 90.0),
        CameraIntrinsics.from_fov(64, 48, 90.0, dist=(-0.2, 0.05, 0.001, -0.001, 0.0)),
    ):
        for stride in (1, 3):
            for _ in range(2):  # the second call reads the cache
                depth = rng.uniform(0.5, 12.0, (48, 64)).astype(np.float32)
                depth[rng.random(depth.shape) < 0.2] = rng.choice([0.0, np.nan, np.inf])
                pts, uv = depth_to_points(depth, intr, mount, stride=stride, return_pixels=True)
                vs, us = np.mgrid[0:48:stride, 0:64:stride]
                z = depth[vs, us].ravel().astype(np.float64)
                ok = np.isfinite(z) & (z > 0.0)
                uv_ref = np.column_stack((us.ravel()[ok], vs.ravel()[ok])).astype(np.float64)
                r_opt, t_opt = camera_extrinsics(mount)
                ref = (pixel_rays(uv_ref, intr) * z[ok, None] - t_opt) @ r_opt
                np.testing.assert_array_equal(uv, uv_ref)
                np.testing.assert_array_equal(pts, ref)


@pytest.mark.parametrize(
    "dist, problem",
    [
        ((0.0, 0.0, 0.0, 0.0, 0.0), ""),
        ((-0.12, 0.03, 0.0015, -0.001, 0.0), ""),  # a real wide-angle lens
        ((50.0, -80.0, 0.0, 0.0, 100.0), ""),  # extreme pincushion, still one ray per pixel
        ((0.0, 0.0, 5.0, 5.0, 0.0), "no ray"),  # tangential terms no lens has: no ray for some pixels
        ((-0.3, 0.0, 0.0, 0.0, 0.0), "project back"),  # barrel bending back before the image's corners
    ],
)
def test_a_distortion_that_is_no_lens_is_told_apart(dist, problem):
    intr = CameraIntrinsics.from_fov(640, 480, 90.0, dist=dist)
    got = distortion_problem(intr)
    assert (problem in got) if problem else got == ""


def test_strong_real_barrel_distortion_is_a_lens():
    # the training data's strongest lens: the iterative undistortion is ~2 px off at the corners, no more
    for fov in (55.0, 90.0, 110.0):
        assert (
            distortion_problem(CameraIntrinsics.from_fov(640, 480, fov, dist=(-0.25, 0.0625, 0, 0, 0))) == ""
        )
