"""PPHT fragments on the BEV, in base_link metres."""

import cv2
import numpy as np

from perception.camera import BevSpec
from perception.lines import HoughConfig, detect_fragments, fragment_components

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
    f = np.array([SPEC.bev_to_base([[100, 10], [100, 200]]), SPEC.bev_to_base([[300, 10], [300, 200]]), [[-5.0, 0], [-4.0, 0]]])
    np.testing.assert_array_equal(fragment_components(f, labels, SPEC), [3, 0, 0])
    assert fragment_components(np.zeros((0, 2, 2)), labels, SPEC).shape == (0,)
