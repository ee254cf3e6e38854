"""Classical segmenter on a ray-cast synthetic lot: white and yellow paint on noisy asphalt, a cast shadow."""

import cv2
import numpy as np
import pytest

from perception.camera import pixel_to_ground
from perception.geometry import CameraIntrinsics, Mount
from perception.segmentation import ClassicalSegmenter, ClassicalSegmenterConfig, Segmenter
from perception.types import SegClass
from tests.perception.synthetic_scene import YELLOW, default_lot, render

INTR = CameraIntrinsics.from_fov(640, 480, 90.0)
MOUNT = Mount(0.95, 0.0, 1.0, 0.0, np.radians(30.0), 0.0)
SHADOW = (3.0, 5.5, -4.0, 1.0)


@pytest.fixture(scope="module")
def lot_image():
    lines = default_lot()
    rgb, paint = render(INTR, MOUNT, lines, np.random.default_rng(7), shadow=SHADOW, blobs=((6.5, 2.6, 1.0),))
    return lines, rgb, paint


def _iou(pred, gt):
    return (pred & gt).sum() / max((pred | gt).sum(), 1)


def test_interface_and_output_classes(lot_image):
    _, rgb, _ = lot_image
    seg = ClassicalSegmenter()
    assert isinstance(seg, Segmenter)
    out = seg.segment(rgb)
    assert out.shape == rgb.shape[:2] and out.dtype == np.uint8
    assert set(np.unique(out)) <= {int(SegClass.GROUND), int(SegClass.MARKING)}
    with pytest.raises(ValueError):
        seg.segment(rgb[..., 0])
    with pytest.raises(ValueError):
        seg.segment(rgb.astype(np.float32))


def test_finds_paint_overall_in_shadow_and_not_asphalt(lot_image):
    _lines, rgb, paint = lot_image
    pred = ClassicalSegmenter().segment(rgb) == SegClass.MARKING
    gt = paint >= 0
    assert _iou(pred, gt) >= 0.75
    # paint inside the cast shadow (40 % light) is found as well as in the sun
    vs, us = np.mgrid[0 : INTR.height, 0 : INTR.width]
    g = pixel_to_ground(np.column_stack((us.ravel(), vs.ravel())), INTR, MOUNT)
    g = g.reshape(INTR.height, INTR.width, 2)
    with np.errstate(invalid="ignore"):
        shade = (g[..., 0] > SHADOW[0] + 0.1) & (g[..., 0] < SHADOW[1] - 0.1)
        shade &= (g[..., 1] > SHADOW[2]) & (g[..., 1] < SHADOW[3] - 0.1)
    assert (gt & shade).sum() > 500
    assert (pred & gt & shade).sum() / (gt & shade).sum() >= 0.85
    # asphalt (away from paint edges) is almost never marked, in sun or shade
    near_paint = cv2.dilate(gt.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    far = ~near_paint & np.isfinite(g[..., 0])
    assert pred[far].mean() < 0.01


def test_white_and_yellow_masks_separate_the_colours(lot_image):
    lines, rgb, paint = lot_image
    white, yellow = ClassicalSegmenter().paint_masks(rgb)
    is_yellow = np.array([ln.colour == YELLOW for ln in lines])
    gt_y = (paint >= 0) & is_yellow[np.maximum(paint, 0)]
    gt_w = (paint >= 0) & ~is_yellow[np.maximum(paint, 0)]
    assert (yellow & gt_y).sum() / gt_y.sum() >= 0.8
    assert (white & gt_w).sum() / gt_w.sum() >= 0.8
    assert (yellow & gt_w).sum() / gt_w.sum() < 0.02
    assert (white & gt_y).sum() / gt_y.sum() < 0.05


def test_large_bright_region_is_not_paint():
    """A light region larger than the background window in the image (a 1.2 m square 2.5 m ahead, ~120 px
    tall) is background, not paint. (Smaller ones are left to the BEV mask filter.)"""
    rgb, _paint = render(INTR, MOUNT, [], np.random.default_rng(3), shadow=None, blobs=((2.5, 0.0, 1.2),))
    inner = np.s_[230:315, 240:400]  # inside the square's image (rows 211-334, columns 174-465)
    pred = ClassicalSegmenter().segment(rgb) == SegClass.MARKING
    assert pred[inner].mean() < 0.05
    # the check can fail: with a window wider than the blob's image the blob counts as paint
    wide = ClassicalSegmenter(ClassicalSegmenterConfig(background_window=0.6)).segment(rgb)
    wide = wide == SegClass.MARKING
    assert wide[inner].mean() > 0.5
