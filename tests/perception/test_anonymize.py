"""Plate detection and blurring on synthetic images with known plate boxes."""

import cv2
import numpy as np
import pytest

from perception.anonymize import (
    Anonymizer,
    PlateDetector,
    available_cascades,
    blur_boxes,
    box_iou,
    evaluate_boxes,
)
from perception.types import SegClass


def _scene(rng, n_cars=3, h=240, w=320):
    """Asphalt with painted lines and coloured cars, each with a light plate carrying dark characters.
    Returns (rgb, seg, plate boxes)."""
    img = np.full((h, w, 3), 90, np.uint8) + rng.integers(-12, 12, (h, w, 1)).astype(np.uint8)
    seg = np.full((h, w), SegClass.GROUND, np.uint8)
    # painted lines: bright, thin, long (must not be taken for plates)
    cv2.line(img, (10, h - 5), (120, 120), (235, 235, 235), 4)
    cv2.line(img, (w - 10, h - 5), (200, 120), (230, 230, 230), 4)
    seg[np.all(img > 200, axis=2)] = SegClass.MARKING
    boxes = []
    slots = rng.permutation(4)[:n_cars]
    for s in slots:
        cw = int(rng.integers(60, 90))
        ch = int(cw * rng.uniform(0.55, 0.8))
        x = 10 + s * 76
        y = int(rng.integers(60, h - ch - 10))
        colour = tuple(
            int(c) for c in rng.choice([(150, 30, 30), (30, 60, 140), (40, 40, 40), (60, 110, 60)])
        )
        cv2.rectangle(img, (x, y), (x + cw, y + ch), colour, -1)
        seg[y : y + ch + 1, x : x + cw + 1] = SegClass.VEHICLE
        pw = int(cw * rng.uniform(0.3, 0.45))
        ph = max(6, int(pw / rng.uniform(2.2, 4.5)))
        px, py = x + (cw - pw) // 2, y + ch - ph - int(rng.integers(3, 8))
        cv2.rectangle(img, (px, py), (px + pw - 1, py + ph - 1), (225, 225, 215), -1)
        for k in range(4):  # characters
            cx = px + 2 + k * (pw - 4) // 4
            cv2.rectangle(img, (cx, py + 2), (cx + max(1, pw // 10), py + ph - 3), (20, 20, 20), -1)
        boxes.append((px, py, pw, ph))
    return img, seg, boxes


def test_plates_found_on_synthetic_scenes():
    rng = np.random.default_rng(0)
    det = PlateDetector()
    tp = fp = fn = 0
    cov = []
    for _ in range(20):
        img, seg, gt = _scene(rng)
        pred = det.detect(img, seg)
        s = evaluate_boxes(pred, gt, img.shape[:2])
        tp, fp, fn = tp + s.tp, fp + s.fp, fn + s.fn
        cov.append(s.covered)
    assert tp / (tp + fn) >= 0.95
    assert tp / (tp + fp) >= 0.9
    assert np.mean(cov) >= 0.97


def test_lines_and_plain_panels_are_not_plates():
    img = np.full((240, 320, 3), 90, np.uint8)
    cv2.line(img, (10, 230), (300, 120), (240, 240, 240), 5)
    cv2.rectangle(img, (100, 40), (160, 60), (235, 235, 235), -1)  # plate-shaped but blank
    assert PlateDetector().detect(img) == []


def test_blur_destroys_detail_inside_and_keeps_outside():
    rng = np.random.default_rng(1)
    img, seg, gt = _scene(rng, n_cars=2)
    anon = Anonymizer(cascades=())
    out, boxes = anon(img, seg)
    assert len(boxes) >= 2
    for x, y, w, h in gt:
        before = img[y : y + h, x : x + w].astype(float)
        after = out[y : y + h, x : x + w].astype(float)
        assert after.std() < 0.5 * before.std()
    far = np.ones(img.shape[:2], bool)
    for x, y, w, h in boxes:
        far[max(0, y - h) : y + 2 * h, max(0, x - w) : x + 2 * w] = False
    assert np.array_equal(out[far], img[far])


def test_known_boxes_are_blurred_even_if_not_detected():
    img = np.zeros((50, 80, 3), np.uint8)
    img[20:30, 30:50:2] = 255  # stripes
    out, boxes = Anonymizer(cascades=())(img, known=[(30, 20, 20, 10)])
    assert (30, 20, 20, 10) in boxes
    assert out[20:30, 30:50].std() < img[20:30, 30:50].std() * 0.5


def test_box_metrics():
    assert box_iou((0, 0, 10, 10), (5, 0, 10, 10)) == pytest.approx(50 / 150)
    s = evaluate_boxes([(0, 0, 10, 10), (50, 50, 5, 5)], [(1, 1, 10, 10), (30, 30, 4, 4)], (100, 100))
    assert (s.tp, s.fp, s.fn) == (1, 1, 1)
    assert s.recall == 0.5 and s.precision == 0.5
    assert s.covered == pytest.approx(100 / 116)
    assert blur_boxes(np.zeros((4, 4, 3), np.uint8), [(10, 10, 3, 3)]).shape == (4, 4, 3)
    # unreadably small ground-truth plates are ignored: not a miss, and finding them is no false positive
    s = evaluate_boxes([(30, 30, 4, 4)], [(1, 1, 10, 10), (30, 30, 4, 4)], (100, 100), min_height=6)
    assert (s.tp, s.fp, s.fn) == (0, 0, 1)


def test_bright_car_body_is_not_a_plate():
    img = np.full((240, 320, 3), 60, np.uint8)
    seg = np.zeros((240, 320), np.uint8)
    cv2.rectangle(img, (100, 100), (190, 135), (200, 200, 200), -1)  # a light-grey car, plate-shaped
    seg[100:136, 100:191] = SegClass.VEHICLE
    assert PlateDetector().detect(img, seg) == []


def test_cascades_load_when_present():
    found = available_cascades()
    if not found:
        pytest.skip("no OpenCV Haar cascades bundled with this cv2 build (faces are not blurred)")
    a = Anonymizer()
    assert a.detect(np.zeros((120, 160, 3), np.uint8)) == []


def test_unreadable_cascade_is_an_error(tmp_path):
    p = tmp_path / "bad.xml"
    p.write_text("<opencv_storage></opencv_storage>")
    with pytest.raises(ValueError, match=r"[Cc]ascade"):
        Anonymizer(cascades=(p,))
