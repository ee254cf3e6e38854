"""PPHT fragments on the BEV, in base_link metres."""

import cv2
import numpy as np
import pytest

from perception.camera import BevSpec
from perception.lines import HoughConfig, detect_fragments, fragment_components, refine_lines
from perception.types import LineSegment

SPEC = BevSpec()


def test_pixel_row_maps_to_metres_exactly():
    bev = np.zeros(SPEC.shape, np.uint8)
    bev[100, 50:300] = 255  # x = 9 - 100.5 * 0.02 = 6.99 m; y from 5 - 50.5*0.02 to 5 - 299.5*0.02
    f = detect_fragments(bev, SPEC)
    assert f.shape == (1, 2, 2)
    ends = sorted(map(tuple, f[0]), key=lambda p: p[1])
    np.testing.assert_allclose(ends, [(6.99, 5 - 299.5 * 0.02), (6.99, 5 - 50.5 * 0.02)], atol=1e-9)


def test_fragments_of_a_painted_line_lie_inside_it_and_cover_it():
    rng = np.random.default_rng(0)
    p0, p1, w = np.array([2.0, -1.0]), np.array([7.0, 1.5]), 0.1
    rc = SPEC.base_to_bev(np.array([p0, p1]))
    bev = np.zeros(SPEC.shape, np.uint8)
    cv2.line(bev, tuple(np.rint(rc[0, ::-1]).astype(int)), tuple(np.rint(rc[1, ::-1]).astype(int)), 255, 5)
    bev[rng.random(bev.shape) < 0.03] = 0  # dropouts
    f = detect_fragments(bev, SPEC)
    assert len(f) >= 1
    u = (p1 - p0) / np.hypot(*(p1 - p0))
    n = np.array([-u[1], u[0]])
    e = f.reshape(-1, 2) - p0
    assert np.abs(e @ n).max() <= w / 2 + 0.02
    t = (e @ u).reshape(-1, 2)
    covered = np.zeros(560, bool)  # 1 cm bins along the 5.59 m line
    for a, b in np.sort(t, axis=1):
        covered[max(int(a * 100), 0) : int(b * 100)] = True
    assert covered[: int(np.hypot(*(p1 - p0)) * 100)].mean() >= 0.9


def test_short_marks_and_empty_masks_give_no_fragments():
    bev = np.zeros(SPEC.shape, np.uint8)
    assert detect_fragments(bev, SPEC).shape == (0, 2, 2)
    bev[200, 100:110] = 255  # 0.2 m, shorter than min_length 0.3 m
    assert len(detect_fragments(bev, SPEC)) == 0
    assert len(detect_fragments(bev, SPEC, HoughConfig(min_length=0.1, threshold=5))) == 1


def test_fragment_components_reads_the_label_under_each_midpoint():
    labels = np.zeros(SPEC.shape, np.int32)
    labels[100, :] = 3
    on_row_100 = SPEC.bev_to_base([[100, 10], [100, 200]])
    elsewhere = SPEC.bev_to_base([[300, 10], [300, 200]])
    f = np.array([on_row_100, elsewhere, [[-5.0, 0], [-4.0, 0]]])
    np.testing.assert_array_equal(fragment_components(f, labels, SPEC), [3, 0, 0])
    assert fragment_components(np.zeros((0, 2, 2)), labels, SPEC).shape == (0,)


def _stripe(p0, p1, w):
    """Filled rotated rectangle of paint (centre line p0 -> p1, width w [m]) in a BEV mask."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    u = (p1 - p0) / np.hypot(*(p1 - p0))
    n = np.array([-u[1], u[0]]) * w / 2
    bev = np.zeros(SPEC.shape, np.uint8)
    rr, cc = np.mgrid[0 : SPEC.shape[0], 0 : SPEC.shape[1]]
    xy = SPEC.bev_to_base(np.column_stack((rr.ravel(), cc.ravel())))
    t, s = (xy - p0) @ u, (xy - p0) @ (n / np.hypot(*n))
    inside = (t >= 0) & (t <= np.hypot(*(p1 - p0))) & (np.abs(s) <= w / 2)
    bev.ravel()[inside] = 255
    return bev


def test_refine_lines_recovers_centre_ends_and_width_from_the_mask():
    p0, p1, w = (2.0, -1.0), (7.0, 1.5), 0.12
    bev = _stripe(p0, p1, w)
    rough = LineSegment((2.03, -0.96), (6.95, 1.53), 0.16, 7)  # 3-5 cm off, too wide
    (fine,) = refine_lines([rough], bev, SPEC)
    ends = sorted([fine.p0, fine.p1])
    np.testing.assert_allclose(ends, [p0, p1], atol=0.015)
    assert abs(fine.width - w) <= 0.02 and fine.support == 7
    # a line without paint under it stays as it was; a neighbour 0.1 m away is not pulled in
    empty = LineSegment((2.0, 3.0), (4.0, 3.0))
    assert refine_lines([empty], bev, SPEC)[0] == empty
    dy = 0.22 / np.cos(np.arctan(0.5))  # a parallel neighbour, centres 0.22 m apart (gap 0.1 m)
    two = np.maximum(bev, _stripe((2.0, -1.0 + dy), (7.0, 1.5 + dy), w))
    (again,) = refine_lines([rough], two, SPEC, passes=2)
    np.testing.assert_allclose(sorted([again.p0, again.p1]), [p0, p1], atol=0.015)


def test_line_ends_lose_half_a_pixel_footprint_along_their_line():
    """A side camera 1 m high, pitched 28° down: a line pointing away from it loses about half of its
    0.16 m pixel footprint at its far end (7 m) and almost nothing at its near end (2 m); a line across
    the view loses a few millimetres at each end."""
    from perception.camera import project_points
    from perception.geometry import CameraIntrinsics, Mount
    from perception.lines import pixel_footprint, pull_ends

    intr = CameraIntrinsics.from_fov(640, 480, 90.0)
    mount = Mount(0.5, 0.26, 1.0, 0.0, np.radians(28.0), np.radians(90.0))
    away = LineSegment((0.5, 2.26), (0.5, 7.26))  # along the camera's line of sight
    across = LineSegment((-1.5, 4.26), (2.5, 4.26))
    foot_far = pixel_footprint(np.array([[0.5, 7.26]]), np.array([[0.0, 1.0]]), intr, mount)[0]
    # the footprint is the inverse image rate: a step of that length moves the projection by one pixel
    uv = project_points(np.array([[0.5, 7.26, 0.0], [0.5, 7.26 + foot_far, 0.0]]), intr, mount)
    assert np.linalg.norm(uv[1] - uv[0]) == pytest.approx(1.0, abs=0.05)
    assert 0.10 < foot_far < 0.25
    (a,) = pull_ends([away], intr, mount)
    assert a.p1[1] == pytest.approx(7.26 - foot_far / 2, abs=0.01) and 7.26 - a.p1[1] > 0.05
    assert a.p0[1] - 2.26 < 0.01
    (c,) = pull_ends([across], intr, mount)
    assert 0.0 < c.p0[0] + 1.5 < 0.02 and 0.0 < 2.5 - c.p1[0] < 0.02


def test_an_end_is_seen_only_with_bare_ground_beyond_it_in_view():
    """A side camera looking left: a line whose near end has ground beyond it and whose far end runs
    under a car is seen at its near end only; a line that leaves the image, and one that leaves the
    bird's-eye region, is not seen there; a mask of unknown classes sees no end."""
    from perception.camera import project_points
    from perception.geometry import CameraIntrinsics, Mount
    from perception.lines import mark_seen_ends
    from perception.types import SegClass

    intr = CameraIntrinsics.from_fov(640, 480, 90.0)
    mount = Mount(0.5, 0.26, 1.0, 0.0, np.radians(28.0), np.radians(90.0))
    spec = BevSpec(x_min=-5.0, x_max=5.0, y_min=1.0, y_max=9.0)
    mask = np.full((480, 640), SegClass.GROUND, np.uint8)
    car = project_points(
        np.array([[-0.5, 6.0, 0.0], [1.5, 6.0, 0.0], [1.5, 8.5, 0.0], [-0.5, 8.5, 0.0]]), intr, mount
    )
    cv2.fillPoly(mask, [np.round(car).astype(np.int32)], int(SegClass.VEHICLE))
    under_car = LineSegment((0.5, 3.0), (0.5, 6.0))
    off_image = LineSegment((-0.5, 4.0), (-9.0, 4.0))  # runs out of the view to the left
    off_bev = LineSegment((2.0, 3.0), (2.0, 8.95))  # stops at the region's far edge
    a, b, c = mark_seen_ends([under_car, off_image, off_bev], mask, intr, mount, spec)
    assert a.seen == (True, False)
    assert b.seen == (True, False)
    assert c.seen == (True, False)
    assert (a.p0, a.p1) == (under_car.p0, under_car.p1)
    other = np.full_like(mask, SegClass.OTHER)
    assert mark_seen_ends([under_car], other, intr, mount, spec)[0].seen == (False, False)
    assert mark_seen_ends([], mask, intr, mount, spec) == []
