"""Line-marking segmentation behind one interface: RGB image in, per-pixel ``SegClass`` out.

``ClassicalSegmenter`` is the baseline without learning. Painted lines are thin, bright (white) or bright and
saturated (yellow) structures on darker asphalt. Its steps:

1. Brightness ``V = max(R, G, B)``, lightly blurred against sensor noise.
2. Adaptive normalisation: the local background (asphalt under the same light) is a grey-scale
   morphological *opening* of ``V`` with a square window wider than any line is thick in the image; the
   opening removes thin bright structures and keeps flat regions, shadows and step edges. The ratio
   ``V / background`` is then independent of the illumination (a line in a cast shadow has the same
   ratio as one in the sun), and ``V - background`` (white top-hat) guards against amplified noise in dark
   areas. The opening runs on a ``work_scale`` down-sampled copy for speed.
3. Colour thresholds in HSV: *white* paint = ratio and top-hat above threshold and low saturation;
   *yellow* paint = ratio and top-hat above (lower) thresholds, hue in the yellow band and enough saturation.
4. A 3x3 opening of the binary result removes single-pixel speckle.

It labels MARKING and GROUND only: vehicles and other structures are left as GROUND. A bright car panel or
sky larger than the window in both image directions is background for step 2, so it is *not* marked;
smaller bright regions (a light object far away, foreshortened) and thin bright edges of objects can be,
and are left to the BEV mask filter (area / elongation / thickness), which also never sees the sky.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import cv2
import numpy as np

from perception.types import SegClass


@runtime_checkable
class Segmenter(Protocol):
    """Anything that turns an (H,W,3) uint8 RGB image into an (H,W) uint8 mask of ``SegClass`` values."""

    def segment(self, rgb: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class ClassicalSegmenterConfig:
    """Thresholds of the classical segmenter.

    background_window: opening window as a fraction of the image height [-] (must exceed the thickest
      line in the image: a 0.1 m line at the bottom of the default camera is ~40 px of 480).
    work_scale: down-sampling factor for the background estimate [-].
    blur_px: Gaussian sigma of the 3x3 noise blur [px]; 0 disables it.
    white_ratio / yellow_ratio: minimum V / background [-].
    min_tophat: minimum V - background [8-bit levels].
    white_max_sat: maximum HSV saturation of white paint [0-255].
    yellow_hue: OpenCV hue band (0-180) of yellow paint; yellow_min_sat: its minimum saturation [0-255].
    """

    background_window: float = 0.11
    work_scale: float = 0.5
    blur_px: float = 0.8
    white_ratio: float = 1.30
    yellow_ratio: float = 1.20
    min_tophat: float = 18.0
    white_max_sat: int = 70
    yellow_hue: tuple[int, int] = (14, 40)
    yellow_min_sat: int = 80


class ClassicalSegmenter:
    """Colour/brightness thresholds with local illumination normalisation (see module docstring)."""

    def __init__(self, config: ClassicalSegmenterConfig = ClassicalSegmenterConfig()):
        self.config = config
        self._speckle = cv2.getStructuringElement(cv2.MORPH_RECT, (3, 3))

    def paint_masks(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(white, yellow) boolean (H,W) masks of painted pixels of an (H,W,3) uint8 RGB image."""
        cfg = self.config
        rgb = np.ascontiguousarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(
                f"ClassicalSegmenter expects an HxWx3 uint8 RGB image, got {rgb.shape} {rgb.dtype}"
            )
        h, w = rgb.shape[:2]
        if cfg.blur_px > 0:
            rgb = cv2.GaussianBlur(rgb, (3, 3), cfg.blur_px)
        hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
        v = hsv[..., 2]
        # local background: opening on a down-sampled copy
        sw, sh = max(8, int(round(w * cfg.work_scale))), max(8, int(round(h * cfg.work_scale)))
        small = cv2.resize(v, (sw, sh), interpolation=cv2.INTER_AREA)
        k = max(3, int(round(cfg.background_window * sh)) | 1)
        bg = cv2.morphologyEx(small, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_RECT, (k, k)))
        # the opening of a down-sampled image is blocky: smooth it a little
        bg = cv2.blur(bg, (3, 3)).astype(np.float32)
        # V >= ratio * (bg + 4) and V >= bg + min_tophat, as one threshold image per colour (built at low
        # resolution, then up-sampled: cheaper than per-pixel float arithmetic at full size)
        masks = []
        for ratio, lo, hi in (
            (cfg.white_ratio, (0, 0, 0), (180, cfg.white_max_sat, 255)),
            (cfg.yellow_ratio, (cfg.yellow_hue[0], cfg.yellow_min_sat, 0), (cfg.yellow_hue[1], 255, 255)),
        ):
            thr = np.maximum(ratio * (bg + 4.0), bg + cfg.min_tophat)
            thr = np.clip(np.ceil(thr), 0, 255).astype(np.uint8)
            thr = cv2.resize(thr, (w, h), interpolation=cv2.INTER_LINEAR)
            m = cv2.bitwise_and(cv2.compare(v, thr, cv2.CMP_GE), cv2.inRange(hsv, lo, hi))
            masks.append(self._despeckle(m))
        return masks[0], masks[1]

    def _despeckle(self, m: np.ndarray) -> np.ndarray:
        # (the 3x3 blur has already widened paint by about a pixel, so far lines 1-2 px thin survive this;
        # blur 0.5 / no blur and a bar-shaped opening were tried: sharper masks, but far stall lines lost
        # or more noise segments on the synthetic test lots)
        return cv2.morphologyEx(m, cv2.MORPH_OPEN, self._speckle) > 0

    def segment(self, rgb: np.ndarray) -> np.ndarray:
        """(H,W,3) uint8 RGB -> (H,W) uint8 ``SegClass`` mask (MARKING where paint, else GROUND)."""
        white, yellow = self.paint_masks(rgb)
        out = np.full(white.shape, int(SegClass.GROUND), dtype=np.uint8)
        out[white | yellow] = int(SegClass.MARKING)
        return out
