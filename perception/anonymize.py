"""Anonymisation of images before anything is written to disk: licence plates and faces.

* :class:`PlateDetector` — a classical detector for plates: bright, low-saturation, filled rectangles
  of a plate's aspect ratio with dark characters inside (white top-hat contrast, contour, rectangle
  fit), optionally restricted to (dilated) vehicle pixels of a segmentation mask. It works on the
  twin's plates and on ordinary light-background plates; it makes no claim on dark plates.
* Haar cascades (``haarcascade_russian_plate_number.xml`` for plates,
  ``haarcascade_frontalface_default.xml`` for faces) are used in addition when they exist in
  ``cv2.data.haarcascades`` or are passed explicitly; nothing is downloaded. (The OpenCV 5
  opencv-python-headless wheel the twin uses has neither the cascade files nor ``CascadeClassifier``,
  so faces are only blurred on a build that has them: see :func:`available_cascades`.)
* :func:`blur_boxes` — a Gaussian blur with a kernel as large as the box (plus a margin) so characters
  are unrecoverable; :class:`Anonymizer` runs the detectors and blurs.
* :func:`evaluate_boxes` — recall / precision at an IoU and the fraction of ground-truth box area
  blurred, for scoring against the sim's known plate boxes.

Boxes are ``(x, y, w, h)`` integer pixels (OpenCV convention).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from perception.types import SegClass

Box = tuple[int, int, int, int]

PLATE_CASCADE = "haarcascade_russian_plate_number.xml"
FACE_CASCADE = "haarcascade_frontalface_default.xml"


def available_cascades() -> dict[str, Path]:
    """OpenCV's bundled cascade files present on this machine, by name (may be empty)."""
    if not hasattr(cv2, "CascadeClassifier"):
        return {}
    base = getattr(getattr(cv2, "data", None), "haarcascades", "")
    out = {}
    for name in (PLATE_CASCADE, FACE_CASCADE):
        p = Path(base) / name if base else None
        if p is not None and p.is_file():
            out[name] = p
    return out


@dataclass(frozen=True)
class PlateConfig:
    """Bright-rectangle plate detector.

    min_contrast / min_ratio: plate brightness above the local background (grey opening of V):
        V - background [8-bit levels] and V / background; relative, so plates in shadow count.
    min_value / max_saturation: HSV limits of the plate background (white or light yellow).
    aspect: (min, max) width / height of the rectangle (EU 4.7, US 2.0, the twin's ~2–5).
    min_area / max_area_frac: rectangle area [px] and its maximum fraction of the image.
    min_fill: contour area / fitted rectangle area (rectangularity).
    min_dark_frac: fraction of pixels inside darker than the plate's median by ``dark_delta`` (the
        characters), which separates plates from plain bright panels and from painted lines. It is
        only required without a segmentation mask: inside vehicle pixels a blank bright rectangle is
        taken as a plate (small or blurred plates show no characters; the twin's plates are blank).
    window_frac: top-hat window as a fraction of the image height.
    vehicle_dilate: [px] dilation of the vehicle mask within which plates are searched.
    min_ring_vehicle: with a mask, the share of a ring around the candidate (a third of its height
        wide) that must be vehicle: a plate sits on a vehicle, a bright car body does not.
    """

    min_contrast: float = 15.0
    min_ratio: float = 1.35
    min_value: int = 45
    max_saturation: int = 90
    aspect: tuple[float, float] = (1.5, 6.0)
    min_area: int = 12
    max_area_frac: float = 0.05
    min_fill: float = 0.70
    min_dark_frac: float = 0.03
    dark_delta: float = 50.0
    window_frac: float = 0.15
    vehicle_dilate: int = 3
    min_ring_vehicle: float = 0.6


class PlateDetector:
    """Licence-plate boxes in an RGB image (see :class:`PlateConfig`)."""

    def __init__(self, params: PlateConfig = PlateConfig()):
        self.params = params

    def detect(self, rgb: np.ndarray, seg: np.ndarray | None = None) -> list[Box]:
        """Plate boxes in an (H,W,3) uint8 RGB image; ``seg`` (H,W SegClass mask) limits the search to
        vehicle pixels (dilated) when given."""
        p = self.params
        h, w = rgb.shape[:2]
        hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
        val = hsv[:, :, 2]
        k = max(3, int(p.window_frac * h) | 1)
        bg = cv2.morphologyEx(val, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_RECT, (k, k))).astype(
            np.float32
        )
        v = val.astype(np.float32)
        cand = (v - bg >= p.min_contrast) & (v >= p.min_ratio * bg) & (val >= p.min_value)
        cand &= hsv[:, :, 1] <= p.max_saturation
        cand = cand.astype(np.uint8)
        # close the characters' holes so the plate is one blob
        cand = cv2.morphologyEx(cand, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_RECT, (5, 3)))
        veh_raw = None
        if seg is not None:
            veh = (np.asarray(seg) == SegClass.VEHICLE).astype(np.uint8)
            veh_raw = veh.astype(bool)
            if p.vehicle_dilate > 0:
                veh = cv2.dilate(veh, np.ones((2 * p.vehicle_dilate + 1,) * 2, np.uint8))
            cand &= veh
        contours, _ = cv2.findContours(cand, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        boxes: list[Box] = []
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        for c in contours:
            area = cv2.contourArea(c)
            if area < p.min_area or area > p.max_area_frac * h * w:
                continue
            (_, _), (rw, rh), _ = cv2.minAreaRect(c)
            if min(rw, rh) < 2:
                continue
            if area / (rw * rh) < p.min_fill:
                continue
            x, y, bw, bh = cv2.boundingRect(c)
            if not (p.aspect[0] <= bw / max(bh, 1) <= p.aspect[1]):
                continue
            patch = gray[y : y + bh, x : x + bw]
            inside = cv2.drawContours(np.zeros((bh, bw), np.uint8), [c - (x, y)], -1, 1, -1).astype(bool)
            vals = patch[inside]
            if len(vals) == 0:
                continue
            dark = (vals < np.median(vals) - p.dark_delta).mean()
            if seg is None and dark < p.min_dark_frac:
                continue
            if veh_raw is not None:
                m = max(2, int(np.ceil(bh / 3)))
                x0, y0, x1, y1 = max(0, x - m), max(0, y - m), min(w, x + bw + m), min(h, y + bh + m)
                ring = veh_raw[y0:y1, x0:x1].copy()
                inner = np.ones_like(ring, dtype=bool)
                inner[y - y0 : y - y0 + bh, x - x0 : x - x0 + bw] = False
                if inner.sum() and ring[inner].mean() < p.min_ring_vehicle:
                    continue
            boxes.append((int(x), int(y), int(bw), int(bh)))
        return boxes


def _cascade_boxes(cascade: cv2.CascadeClassifier, rgb: np.ndarray, min_size: int) -> list[Box]:
    gray = cv2.equalizeHist(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
    found = cascade.detectMultiScale(gray, scaleFactor=1.1, minNeighbors=4, minSize=(min_size, min_size))
    return [tuple(int(v) for v in b) for b in (found if len(found) else [])]


def blur_boxes(rgb: np.ndarray, boxes: list[Box], margin: float = 0.15) -> np.ndarray:
    """Copy of ``rgb`` with each box (grown by ``margin`` of its size) Gaussian-blurred with a kernel
    about the box's height, so characters and faces are not recoverable. Boxes are clipped to the image."""
    out = rgb.copy()
    h, w = rgb.shape[:2]
    for x, y, bw, bh in boxes:
        mx, my = int(np.ceil(margin * bw)) + 1, int(np.ceil(margin * bh)) + 1
        x0, y0 = max(0, x - mx), max(0, y - my)
        x1, y1 = min(w, x + bw + mx), min(h, y + bh + my)
        if x1 <= x0 or y1 <= y0:
            continue
        roi = out[y0:y1, x0:x1]
        k = max(3, (max(y1 - y0, 2) // 2) | 1)
        blurred = cv2.GaussianBlur(roi, (k, k), 0)
        blurred = cv2.GaussianBlur(blurred, (k, k), 0)
        out[y0:y1, x0:x1] = blurred
    return out


@dataclass
class Anonymizer:
    """Detect plates (and faces, when a cascade is available) and blur them.

    plate: the bright-rectangle detector; cascades: extra cascade files to run (default: the bundled
    plate and face cascades that exist on this machine).
    """

    plate: PlateDetector = field(default_factory=PlateDetector)
    cascades: tuple[Path, ...] | None = None
    min_cascade_px: int = 16

    def __post_init__(self):
        paths = tuple(available_cascades().values()) if self.cascades is None else tuple(self.cascades)
        self._cascades = []
        if paths and not hasattr(cv2, "CascadeClassifier"):
            raise ValueError(
                f"{paths[0]}: this OpenCV build ({cv2.__version__}) has no CascadeClassifier "
                "(OpenCV 5 moved it out of the main modules); run without cascades"
            )
        for p in paths:
            c = cv2.CascadeClassifier(str(p))
            if c.empty():
                raise ValueError(f"{p}: not a readable OpenCV cascade file")
            self._cascades.append(c)

    @property
    def has_face_detector(self) -> bool:
        return any(Path(p).name == FACE_CASCADE for p in (self.cascades or available_cascades().values()))

    def detect(self, rgb: np.ndarray, seg: np.ndarray | None = None) -> list[Box]:
        """All boxes to blur in an (H,W,3) uint8 RGB image."""
        boxes = self.plate.detect(rgb, seg)
        for c in self._cascades:
            boxes += _cascade_boxes(c, rgb, self.min_cascade_px)
        return boxes

    def __call__(
        self, rgb: np.ndarray, seg: np.ndarray | None = None, known: list[Box] | tuple = ()
    ) -> tuple[np.ndarray, list[Box]]:
        """(blurred copy, boxes): detected boxes plus any ``known`` ones (e.g. the sim's plate boxes)."""
        boxes = self.detect(rgb, seg) + [tuple(int(v) for v in b) for b in known]
        return blur_boxes(rgb, boxes), boxes


def box_iou(a: Box, b: Box) -> float:
    ax1, ay1, bx1, by1 = a[0] + a[2], a[1] + a[3], b[0] + b[2], b[1] + b[3]
    iw = max(0, min(ax1, bx1) - max(a[0], b[0]))
    ih = max(0, min(ay1, by1) - max(a[1], b[1]))
    inter = iw * ih
    union = a[2] * a[3] + b[2] * b[3] - inter
    return inter / union if union > 0 else 0.0


@dataclass(frozen=True)
class BoxScore:
    """Detections against ground truth: true/false positives, misses, and the fraction of the ground-
    truth boxes' pixels that the blur covers (what matters for privacy)."""

    tp: int
    fp: int
    fn: int
    covered: float

    @property
    def recall(self) -> float:
        return self.tp / (self.tp + self.fn) if self.tp + self.fn else 1.0

    @property
    def precision(self) -> float:
        return self.tp / (self.tp + self.fp) if self.tp + self.fp else 1.0


def evaluate_boxes(
    pred: list[Box],
    gt: list[Box],
    shape: tuple[int, int],
    iou: float = 0.3,
    margin: float = 0.15,
    min_height: int = 0,
) -> BoxScore:
    """Greedy one-to-one matching by IoU ≥ ``iou``; ``covered`` = blurred GT pixels / GT pixels, with the
    blur region of :func:`blur_boxes` (boxes grown by ``margin``) in an image of ``shape`` (H, W).

    Ground-truth boxes lower than ``min_height`` [px] (too small to read) are ignored: neither misses
    when not found nor false positives when found.
    """
    small = [g for g in gt if g[3] < min_height]
    gt = [g for g in gt if g[3] >= min_height]
    pred = [
        q
        for q in pred
        if not any(box_iou(q, g) >= iou for g in small) or any(box_iou(q, g) >= iou for g in gt)
    ]
    pairs = sorted(
        ((box_iou(p, g), i, j) for i, p in enumerate(pred) for j, g in enumerate(gt)), reverse=True
    )
    used_p, used_g = set(), set()
    for v, i, j in pairs:
        if v < iou:
            break
        if i in used_p or j in used_g:
            continue
        used_p.add(i)
        used_g.add(j)
    h, w = shape
    blurred = np.zeros((h, w), bool)
    for x, y, bw, bh in pred:
        mx, my = int(np.ceil(margin * bw)) + 1, int(np.ceil(margin * bh)) + 1
        blurred[max(0, y - my) : y + bh + my, max(0, x - mx) : x + bw + mx] = True
    gt_px = np.zeros((h, w), bool)
    for x, y, bw, bh in gt:
        gt_px[max(0, y) : y + bh, max(0, x) : x + bw] = True
    covered = float((blurred & gt_px).sum() / gt_px.sum()) if gt_px.any() else 1.0
    return BoxScore(len(used_p), len(pred) - len(used_p), len(gt) - len(used_g), covered)
