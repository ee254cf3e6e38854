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


def _plain_filter(spec, cfg, bev):
    """The filter written plainly on the whole BEV, one component at a time."""
    m = spec.m_per_px
    f = MaskFilter(spec, cfg)
    mask = cv2.bitwise_and(cv2.compare(bev, 0, cv2.CMP_GT), f.keep_region * 255)
    dist = cv2.distanceTransform(mask, cv2.DIST_L2, 5)
    if dist.max() > f._radius_px:
        thick = cv2.morphologyEx(mask, cv2.MORPH_OPEN, f._disk)
        mask = cv2.bitwise_and(mask, cv2.bitwise_not(cv2.dilate(thick, f._grow)))
        dist = cv2.distanceTransform(mask, cv2.DIST_L2, 5)
    n, labels, st, _ = cv2.connectedComponentsWithStatsWithAlgorithm(mask, 8, cv2.CV_32S, cv2.CCL_GRANA)
    out, kept, stats = np.zeros_like(mask), np.zeros(mask.shape, np.int32), []
    for i in range(1, n):
        area = st[i, cv2.CC_STAT_AREA] * m * m
        thickness, elong, keep = float("nan"), 0.0, False
        if area >= cfg.min_area:
            thickness = max(2.0 * float(dist[labels == i].max()) - 1.0, 1.0) * m
            elong = area / thickness**2
            keep = elong >= cfg.min_elongation
        if keep:
            out[labels == i], kept[labels == i] = 255, i
        stats.append((i, float(area), thickness, float(elong), bool(keep)))
    return out, kept, stats


def test_filter_on_the_paints_bounding_box_is_the_filter_on_the_whole_bev():
    # lines, blobs and specks anywhere, at the crop's and the image's edges, on odd and even offsets:
    # the same mask, the same labels and the same statistics as the plain whole-image filter
    rng = np.random.default_rng(11)
    cfg = MaskFilterConfig()
    for _ in range(40):
        bev = np.zeros(SPEC.shape, np.uint8)
        for _ in range(int(rng.integers(1, 25))):
            p = (int(rng.integers(0, bev.shape[1])), int(rng.integers(0, bev.shape[0])))
            if rng.random() < 0.4:
                cv2.circle(bev, p, int(rng.integers(1, 20)), 255, -1)
            else:
                q = (int(rng.integers(0, bev.shape[1])), int(rng.integers(0, bev.shape[0])))
                cv2.line(bev, p, q, int(rng.integers(1, 256)), int(rng.integers(1, 10)))
        if rng.random() < 0.3:  # a small patch only: the crop is far from every image edge
            bev[: bev.shape[0] // 3] = 0
            bev[:, : bev.shape[1] // 3] = 0
        out, kept, stats = MaskFilter(SPEC, cfg).apply_with_stats(bev)
        ref_out, ref_kept, ref_stats = _plain_filter(SPEC, cfg, bev)
        np.testing.assert_array_equal(out, ref_out)
        np.testing.assert_array_equal(kept, ref_kept)
        got = [(s.label, s.area, s.thickness, s.elongation, s.kept) for s in stats]
        assert len(got) == len(ref_stats)
        for a, b in zip(got, ref_stats):
            assert a[:2] == b[:2] and a[3:] == b[3:]
            assert a[2] == b[2] or (np.isnan(a[2]) and np.isnan(b[2]))
