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
        return self.apply_with_stats(bev)[0]

    def apply_labelled(self, bev: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(filtered uint8 0/255 mask, int32 connected-component labels of the kept paint, 0 elsewhere)."""
        out, labels, _ = self.apply_with_stats(bev)
        return out, labels

    def apply_with_stats(self, bev: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[ComponentStats]]:
        """(filtered uint8 0/255 mask, int32 labels of the kept components (0 elsewhere), statistics of
        every component of the thin remainder)."""
        cfg, m = self.config, self.spec.m_per_px
        mask = cv2.compare(bev, 0, cv2.CMP_GT)
        mask = cv2.bitwise_and(mask, mask, mask=self.keep_region)  # 1. far-field crop
        if not mask.any():
            return mask, np.zeros(mask.shape, np.int32), []
        dist = cv2.distanceTransform(mask, cv2.DIST_L2, 5)
        if dist.max() > self._radius_px:  # 2. thick regions (only when there are any)
            thick = cv2.morphologyEx(mask, cv2.MORPH_OPEN, self._disk)
            mask = cv2.bitwise_and(mask, cv2.bitwise_not(cv2.dilate(thick, self._grow)))
            dist = cv2.distanceTransform(mask, cv2.DIST_L2, 5)
        # 3. components (Grana's block-based labelling: ~2x faster here than OpenCV's default)
        n, labels, st, _ = cv2.connectedComponentsWithStatsWithAlgorithm(mask, 8, cv2.CV_32S, cv2.CCL_GRANA)
        stats, keep = [], np.zeros(max(n, 1), dtype=bool)
        out, kept = np.zeros(mask.shape, np.uint8), np.zeros(mask.shape, np.int32)
        for i in range(1, n):
            area = st[i, cv2.CC_STAT_AREA] * m * m
            thickness, elong = float("nan"), 0.0
            if area >= cfg.min_area:
                x, y, w, h = st[i, :4]
                win = labels[y : y + h, x : x + w] == i
                dmax = float(dist[y : y + h, x : x + w][win].max())
                thickness = max(2.0 * dmax - 1.0, 1.0) * m  # a w-pixel stripe has centre distance (w+1)/2
                elong = area / thickness**2
                keep[i] = elong >= cfg.min_elongation
                if keep[i]:  # copy the component through its bounding box (cheaper than a full-size where)
                    out[y : y + h, x : x + w][win] = 255
                    kept[y : y + h, x : x + w][win] = i
            stats.append(ComponentStats(i, float(area), thickness, float(elong), bool(keep[i])))
        return out, kept, stats
