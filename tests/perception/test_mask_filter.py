"""BEV mask filter: keeps line-like paint, drops blobs, specks, thick regions and the far field."""

import cv2
import numpy as np

from perception.camera import BevSpec
from perception.mask_filter import MaskFilter, MaskFilterConfig

SPEC = BevSpec()


def rect(img, centre, length, width, yaw=0.0):
    """Fill a rotated rectangle (centre (x, y) [m], length along yaw, width [m]) in a BEV image."""
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = length / 2, width / 2
    local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
    xy = np.asarray(centre) + local @ np.array([[c, s], [-s, c]])
    rc = SPEC.base_to_bev(xy)
    cv2.fillPoly(img, [np.rint(rc[:, ::-1]).astype(np.int32)], 255)
    return img


def disk(img, centre, radius):
    r, c = SPEC.base_to_bev([centre])[0]
    cv2.circle(img, (int(round(c)), int(round(r))), int(round(radius / SPEC.m_per_px)), 255, -1)
    return img


def at(img, xy):
    r, c = np.rint(SPEC.base_to_bev([xy])[0]).astype(int)
    return img[r, c]


def test_keeps_lines_drops_blobs_specks_and_squares():
    bev = np.zeros(SPEC.shape, np.uint8)
    rect(bev, (4.0, 1.0), 3.0, 0.1, 0.2)  # a line
    rect(bev, (5.0, -1.0), 2.0, 0.12, 1.3)  # another, steep
    disk(bev, (3.0, -3.0), 0.25)  # a 0.5 m blob (thick)
    rect(bev, (6.0, 3.0), 0.25, 0.25)  # a square: thin enough, not elongated
    rect(bev, (2.0, 3.5), 0.06, 0.06)  # a speck
    out, labels, stats = MaskFilter(SPEC).apply_with_stats(bev)
    assert out.dtype == np.uint8 and set(np.unique(out)) <= {0, 255}
    assert at(out, (4.0, 1.0)) and at(out, (5.0, -1.0))
    assert not at(out, (3.0, -3.0)) and not at(out, (6.0, 3.0)) and not at(out, (2.0, 3.5))
    kept = [s for s in stats if s.kept]
    assert len(kept) == 2 and len(np.unique(labels[labels > 0])) == 2
    for s in kept:
        assert 0.08 <= s.thickness <= 0.16  # 0.10 and 0.12 m lines, +-1 px of rasterisation
        assert s.elongation > 10
    # the line keeps almost all its pixels
    n_line = (rect(np.zeros_like(bev), (4.0, 1.0), 3.0, 0.1, 0.2) > 0).sum()
    n_line += (rect(np.zeros_like(bev), (5.0, -1.0), 2.0, 0.12, 1.3) > 0).sum()
    assert (out > 0).sum() >= 0.95 * n_line


def test_thick_region_is_cut_off_a_line_that_touches_it():
    bev = np.zeros(SPEC.shape, np.uint8)
    rect(bev, (4.0, 0.0), 4.0, 0.1)  # line from x=2 to x=6
    rect(bev, (6.3, 0.0), 0.8, 0.8)  # a car-panel-sized bright patch at its end
    out = MaskFilter(SPEC).apply(bev)
    assert at(out, (3.0, 0.0)) and at(out, (5.5, 0.0))
    assert not at(out, (6.3, 0.0)) and not at(out, (6.3, 0.3))
    # the check can fail: without cutting the patch off, line + patch is one component that is not
    # line-like, and the line is lost with it
    loose = MaskFilter(SPEC, MaskFilterConfig(max_thickness=1.0)).apply(bev)
    assert not at(loose, (3.0, 0.0))


def test_joined_stall_lines_stay_as_one_component():
    bev = np.zeros(SPEC.shape, np.uint8)
    rect(bev, (4.0, 0.0), 5.0, 0.1)
    for x in (2.5, 4.0, 5.5):
        rect(bev, (x, 1.4), 2.8, 0.1, np.pi / 2)
    out, _labels, stats = MaskFilter(SPEC).apply_with_stats(bev)
    assert len([s for s in stats if s.kept]) == 1
    assert at(out, (4.0, 2.5)) and at(out, (6.0, 0.0))


def test_far_field_and_lateral_crop():
    bev = np.zeros(SPEC.shape, np.uint8)
    rect(bev, (5.0, 0.0), 7.8, 0.1)  # x 1.1 .. 8.9
    cfg = MaskFilterConfig(max_range=6.0, origin_xy=(0.95, 0.0), max_lateral=2.0)
    out = MaskFilter(SPEC, cfg).apply(bev)
    assert at(out, (6.5, 0.0)) and not at(out, (7.5, 0.0))
    side = rect(np.zeros(SPEC.shape, np.uint8), (4.0, 3.0), 3.0, 0.1)
    assert not MaskFilter(SPEC, cfg).apply(side).any()
    assert not MaskFilter(SPEC).apply(np.zeros(SPEC.shape, np.uint8)).any()
