"""Planar polylines, rings and boxes: repeated points, shoelace area, orientation, box corners."""

from __future__ import annotations

import math

import numpy as np
import pytest

from perception.geometry import box_corners, ccw, drop_repeated_points, signed_area, wrap_angle
from perception.types import Footprint

RECT_CW = np.array([[0.0, 0.0], [0.0, 2.0], [3.0, 2.0], [3.0, 0.0]])


def test_drop_repeated_points_keeps_the_first_of_each_run():
    xy = [[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [1.0, 1e-12], [1.0, 1.0], [0.0, 0.0]]
    out = drop_repeated_points(xy)
    assert out.tolist() == [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 0.0]]  # a later return is kept
    assert drop_repeated_points(np.zeros((3, 2))).tolist() == [[0.0, 0.0]]
    assert drop_repeated_points([[0.0, 0.0], [0.05, 0.0]], tol=0.1).shape == (1, 2)


def test_signed_area_golden_open_and_closed():
    assert signed_area(RECT_CW) == -6.0
    assert signed_area(RECT_CW[::-1]) == 6.0
    assert signed_area(np.vstack([RECT_CW, RECT_CW[:1]])) == -6.0  # a repeated first point adds nothing
    assert signed_area([[0, 0], [4, 0], [0, 3]]) == 6.0


def test_ccw_reverses_a_clockwise_ring_and_keeps_a_counter_clockwise_one():
    r = ccw(RECT_CW)
    assert np.array_equal(r, RECT_CW[::-1]) and signed_area(r) > 0
    again = ccw(r)
    assert again is r  # already counter-clockwise: the same array, no copy


def test_box_corners_golden():
    # 4 m × 2 m box at (1, 2) heading north: its right side is east of the centre, running south to north
    xy = box_corners((1.0, 2.0), math.pi / 2, 4.0, 2.0)
    assert np.allclose(xy, [[2.0, 0.0], [2.0, 4.0], [0.0, 4.0], [0.0, 0.0]], atol=1e-12)
    assert signed_area(xy) == pytest.approx(8.0)


@pytest.mark.parametrize("yaw", [-2.5, -0.3, 0.0, 0.7, 3.1])
def test_box_corners_are_a_counter_clockwise_rectangle(yaw):
    xy = box_corners(np.array([-3.0, 5.0]), yaw, 4.7, 1.8)
    sides = np.linalg.norm(np.roll(xy, -1, axis=0) - xy, axis=1)
    assert np.allclose(sides, [4.7, 1.8, 4.7, 1.8])
    assert signed_area(xy) == pytest.approx(4.7 * 1.8)
    assert np.allclose(xy.mean(axis=0), [-3.0, 5.0])
    first = xy[1] - xy[0]  # the right side, rear to front: along the heading
    assert math.atan2(first[1], first[0]) == pytest.approx(math.atan2(math.sin(yaw), math.cos(yaw)))


def test_footprint_corners_are_its_box():
    fp = Footprint((2.0, -1.0), 4.5, 1.9, 0.4, frame="map")
    assert np.array_equal(fp.corners(), box_corners((2.0, -1.0), 0.4, 4.5, 1.9))


def test_wrap_angle_of_a_scalar_is_the_array_computation_bit_for_bit():
    rng = np.random.default_rng(0)
    a = np.concatenate(
        (
            rng.uniform(-20.0, 20.0, 20000),
            rng.uniform(-1e6, 1e6, 2000),
            [0.0, -0.0, np.pi, -np.pi, 2 * np.pi, -3 * np.pi, 1e300, -1e300, np.nextafter(-np.pi, 0.0)],
        )
    )
    got = np.array([wrap_angle(float(v)) for v in a])
    np.testing.assert_array_equal(got.view(np.int64), wrap_angle(a).view(np.int64))
    assert isinstance(wrap_angle(np.float64(7.0)), float) and wrap_angle(3) == 3.0
