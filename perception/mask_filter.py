"""Mask filter on the metric BEV: keep thin, line-like paint; drop blobs, thick regions and
the unreliable far field.

Steps, on a binary BEV mask with ``BevSpec`` geometry:

1. Far-field crop: clear every pixel farther than ``max_range`` [m] from the camera's ground point (IPM
   error grows with range and pitch error) and beyond ``max_lateral`` [m] of the robot's x axis.
2. Thick regions: a binary opening with a disk of diameter ``max_thickness`` [m] keeps exactly the parts that
   a disk that thick fits into (a car panel, a painted arrow head, a glare patch); those parts, grown by one
   pixel, are removed. Thin lines attached to them survive.
3. Connected components (8-connected) of what remains, each kept only if its area >= ``min_area`` [m^2] and
   its elongation ``area / thickness^2`` >= ``min_elongation`` [-], with thickness = 2 x the largest
   distance-transform value in the component minus one pixel [m] (thickness NaN
   for components already dropped by area). For a straight stripe that is ~length / width; for an
   L, T or comb of connected stall lines it is the summed length over the width, so joined lines stay.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from perception.camera import BevSpec


@dataclass(frozen=True)
class MaskFilterConfig:
    """max_range: far-field crop, radius from ``origin_xy`` [m]; max_lateral: |y| crop [m];
    max_thickness: thicker parts are removed [m]; min_area [m^2]; min_elongation [-];
    origin_xy: where range is measured from in ``base_link`` [m] (the camera's ground point)."""

    max_range: float = 8.0
    max_lateral: float = 5.0
    max_thickness: float = 0.3
    min_area: float = 0.02
    min_elongation: float = 6.0
    origin_xy: tuple[float, float] = (0.95, 0.0)


@dataclass(frozen=True)
class ComponentStats:
    """One connected component: label, area [m^2], thickness [m], elongation [-], kept?"""

    label: int
    area: float
    thickness: float
    elongation: float
    kept: bool


class MaskFilter:
    """Precomputes the crop for one ``BevSpec``; ``apply(bev) -> filtered`` (uint8 0/255)."""

    def __init__(self, spec: BevSpec, config: MaskFilterConfig = MaskFilterConfig()):
        self.spec, self.config = spec, config
        rows, cols = spec.shape
        rr, cc = np.mgrid[0:rows, 0:cols]
        xy = spec.bev_to_base(np.column_stack((rr.ravel(), cc.ravel()))).reshape(rows, cols, 2)
        rng_ = np.hypot(xy[..., 0] - config.origin_xy[0], xy[..., 1] - config.origin_xy[1])
        keep = (rng_ <= config.max_range) & (np.abs(xy[..., 1]) <= config.max_lateral)
        self.keep_region = keep.astype(np.uint8)
        d = max(3, int(round(config.max_thickness / spec.m_per_px)) | 1)
        self._disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (d, d))
        self._radius_px = d / 2.0
        self._grow = cv2.getStructuringElement(cv2.MORPH_RECT, (3, 3))

    def apply(self, bev: np.ndarray) -> np.ndarray:
        """Filtered copy of a BEV mask (any nonzero = paint) as uint8 0/255."""
        return self._filter(bev)[0]

    def apply_labelled(self, bev: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(filtered uint8 0/255 mask, int32 connected-component labels of the kept paint, 0 elsewhere)."""
        out, labels, _ = self._filter(bev)
        return out, labels

    def apply_with_stats(self, bev: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[ComponentStats]]:
        """(filtered uint8 0/255 mask, int32 labels of the kept components (0 elsewhere), statistics of
        every component of the thin remainder)."""
        out, kept, comp = self._filter(bev)
        if comp is None:
            return out, kept, []
        area, thickness, elong, keep = comp
        stats = [
            ComponentStats(i, float(area[i]), float(thickness[i]), float(elong[i]), bool(keep[i]))
            for i in range(1, len(area))
        ]
        return out, kept, stats

    def _filter(self, bev: np.ndarray):
        """(filtered mask, kept labels, per-label (area, thickness, elongation, kept) arrays or None).

        The morphology and labelling run on the bounding box of the cropped paint grown by a margin that
        the distance transform (5×5 mask) and the opening's disk cannot see past, its corner on even rows
        and columns (the block-based labelling's 2×2 grid stays aligned, so the labels are those of the
        whole image): the same result as on the whole BEV, at the cost of the paint's area."""
        cfg, m = self.config, self.spec.m_per_px
        mask = cv2.compare(bev, 0, cv2.CMP_GT)
        mask = cv2.bitwise_and(mask, mask, mask=self.keep_region)  # 1. far-field crop
        x, y, w, h = cv2.boundingRect(mask)
        if w == 0 or h == 0:
            return mask, np.zeros(mask.shape, np.int32), None
        pad = int(np.ceil(self._radius_px)) + 3
        r0, c0 = max(0, y - pad) & ~1, max(0, x - pad) & ~1
        r1, c1 = min(mask.shape[0], y + h + pad), min(mask.shape[1], x + w + pad)
        roi = np.s_[r0:r1, c0:c1]
        sub = mask[roi]
        dist = cv2.distanceTransform(sub, cv2.DIST_L2, 5)
        if dist.max() > self._radius_px:  # 2. thick regions (only when there are any)
            thick = cv2.morphologyEx(sub, cv2.MORPH_OPEN, self._disk)
            sub = cv2.bitwise_and(sub, cv2.bitwise_not(cv2.dilate(thick, self._grow)))
            dist = cv2.distanceTransform(sub, cv2.DIST_L2, 5)
        # 3. components (Grana's block-based labelling: ~2x faster here than OpenCV's default)
        n, labels, st, _ = cv2.connectedComponentsWithStatsWithAlgorithm(sub, 8, cv2.CV_32S, cv2.CCL_GRANA)
        # per component: area, thickness from its largest distance (over its pixels), elongation
        area = st[:, cv2.CC_STAT_AREA] * m * m
        pix = np.flatnonzero(labels)
        lab = labels.ravel()[pix]
        dmax = np.zeros(n, np.float32)
        np.maximum.at(dmax, lab, dist.ravel()[pix])
        big = area >= cfg.min_area
        big[0] = False
        # a w-pixel stripe has centre distance (w+1)/2
        thickness = np.where(big, np.maximum(2.0 * dmax.astype(np.float64) - 1.0, 1.0) * m, np.nan)
        elong = np.where(big, area / np.where(big, thickness, 1.0) ** 2, 0.0)
        keep = big & (elong >= cfg.min_elongation)
        on = pix[keep[lab]]
        o, k = np.zeros(sub.shape, np.uint8), np.zeros(sub.shape, np.int32)
        o.ravel()[on] = 255
        k.ravel()[on] = labels.ravel()[on]
        out, kept = np.zeros(mask.shape, np.uint8), np.zeros(mask.shape, np.int32)
        out[roi], kept[roi] = o, k
        return out, kept, (area, thickness, elong, keep)
