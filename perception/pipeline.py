"""The perception orchestrator: one camera frame in, metric line markings (and, when the
optional detectors are plugged in, vehicle footprints and laser guidelines) out, with per-stage timing.

``Pipeline.step`` reads like the method section: segment -> (vehicles) -> (depth check: with a depth image,
marking pixels on raised surfaces are dropped) -> IPM -> filter -> detect (PPHT)
-> cluster -> refine (re-fit each clustered line on the full-resolution BEV, take the half image pixel the
BEV adds past each end off it, then join lines that meet at their centre-line intersection) -> colour
(white or yellow, from the image's paint pixels along each line) -> ends (which ends have bare ground
beyond them in the mask: the paint's own ends, not cut by the view or a car) -> (laser guidelines). Each
stage's wall time [s] is in ``timing``.

The optional slots take any object with a ``detect`` method (``VehicleDetector``, ``GuidelineExtractor``
below); without them the pipeline returns no footprints / guidelines.

``Pipeline.step_top_down`` takes an image that is already a metric bird's-eye view (an around-view
monitor's, or any rectified top-down image) with its :class:`TopDownView` (metres per pixel, where
``base_link`` is in it and which way is forward) instead of a camera's image: segment -> resample the
marking mask into the pipeline's BEV by the view's affine map (IPM skipped: the image is on the ground
already) -> filter (range measured from ``base_link``'s origin) -> detect -> cluster -> refine, the same
stages and settings as a camera frame, so such images feed the same line map. It finds no vehicle
footprints (those need a camera model or depth).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Protocol, runtime_checkable

import cv2
import numpy as np

from perception.camera import BevSpec, BevWarper, ground_depth_map
from perception.clustering import ClusterConfig, cluster_fragments, snap_junctions
from perception.geometry import CameraIntrinsics, Mount
from perception.lines import (
    HoughConfig,
    detect_fragments,
    fragment_components,
    mark_seen_ends,
    paint_colour,
    pull_ends,
    refine_lines,
)
from perception.mask_filter import MaskFilter, MaskFilterConfig
from perception.segmentation import Segmenter
from perception.types import Footprint, LineSegment, SegClass


@runtime_checkable
class VehicleDetector(Protocol):
    """Vehicle footprints from the segmentation mask (ground-contact pixels + IPM) and/or a depth image.

    Called as ``detect(mask, intrinsics, mount, depth)``: mask (H,W) uint8 ``SegClass``; depth (H,W) [m] or
    None; returns footprints in ``base_link``.
    """

    def detect(
        self, mask: np.ndarray, intrinsics: CameraIntrinsics, mount: Mount, depth: np.ndarray | None
    ) -> Sequence[Footprint]: ...


@runtime_checkable
class GuidelineExtractor(Protocol):
    """Laser guideline extraction (Wanayuth et al.); called as ``detect(scan)`` with whatever scan object the
    caller passes to ``Pipeline.step(..., scan=...)``."""

    def detect(self, scan: Any) -> Sequence[Any]: ...


@dataclass(frozen=True)
class TopDownView:
    """Where a bird's-eye image lies on the ground: ``m_per_px`` [m/px]; ``origin_px`` (u, v) [px] the
    pixel of ``base_link``'s origin (column, row; (0, 0) the centre of the top-left pixel); ``yaw`` [rad]
    the direction of the image's up in ``base_link`` (0: up is forward and left is left; π/2: up is
    ``base_link``'s left)."""

    m_per_px: float
    origin_px: tuple[float, float]
    yaw: float = 0.0

    def __post_init__(self):
        if not self.m_per_px > 0.0:
            raise ValueError(f"TopDownView needs m_per_px > 0, got {self.m_per_px}")

    def _rot(self) -> np.ndarray:
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return np.array([[c, -s], [s, c]])

    def to_base(self, uv: np.ndarray) -> np.ndarray:
        """(N,2) image (u, v) [px] -> (N,2) ``base_link`` (x, y) [m]."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        up_left = (
            np.column_stack((self.origin_px[1] - uv[:, 1], self.origin_px[0] - uv[:, 0])) * self.m_per_px
        )
        return up_left @ self._rot().T

    def from_base(self, xy: np.ndarray) -> np.ndarray:
        """(N,2) ``base_link`` (x, y) [m] -> (N,2) image (u, v) [px]; inverse of :meth:`to_base`."""
        up_left = np.asarray(xy, dtype=np.float64).reshape(-1, 2) @ self._rot() / self.m_per_px
        return np.column_stack((self.origin_px[0] - up_left[:, 1], self.origin_px[1] - up_left[:, 0]))

    def affine_to_bev(self, spec: BevSpec) -> np.ndarray:
        """2×3 affine map image (u, v) -> ``spec``'s BEV (col, row) (OpenCV order, for ``warpAffine``)."""
        a = np.eye(3)
        a[:2, :2] = -self._rot() @ np.array([[0.0, 1.0], [1.0, 0.0]]) * self.m_per_px  # d(x, y)/d(u, v)
        a[:2, 2] = self.to_base(np.zeros((1, 2)))[0]
        return (spec.bev_from_ground() @ a)[:2]


@dataclass(frozen=True)
class PipelineConfig:
    """All parameters of the camera line pipeline. ``warp_method``: auto | remap | perspective (BevWarper).
    ``refine``: re-fit the clustered lines on the full-resolution BEV (``lines.refine_lines``).
    The mask filter's range crop is measured from the camera's ground point (the mount's x, y)."""

    bev: BevSpec = BevSpec()
    mask_filter: MaskFilterConfig = MaskFilterConfig()
    hough: HoughConfig = HoughConfig()
    clustering: ClusterConfig = ClusterConfig()
    warp_method: str = "auto"
    refine: bool = True
    # With a depth image, marking pixels whose depth is shorter than the ground's along the same ray by
    # more than ground_rel × ground depth + ground_abs [m] lie on something above the ground (a vehicle's
    # bodywork, the top of a 0.15 m kerb: 14 % short seen from 1.1 m): IPM would move them metres away,
    # so they are dropped. 0.08 is 2.4 σ of the D455's depth noise at 8 m. None: off.
    ground_rel: float | None = 0.08
    ground_abs: float = 0.05


@dataclass(frozen=True, eq=False)
class PerceptionResult:
    """Output of one ``Pipeline.step``.

    lines: one segment per painted line in ``base_link``; footprints / guidelines: from the optional
    detectors (empty without them); mask: (H,W) uint8 ``SegClass`` image; bev: (rows, cols) uint8 0/255
    filtered BEV marking mask; fragments: (N,2,2) PPHT fragments [m]; timing: seconds per stage.
    """

    lines: tuple[LineSegment, ...]
    footprints: tuple[Footprint, ...]
    guidelines: tuple[Any, ...]
    mask: np.ndarray
    bev: np.ndarray
    fragments: np.ndarray
    timing: dict[str, float] = field(default_factory=dict)


class _StageClock:
    """Runs one stage and records its wall time [s] under its name."""

    def __init__(self):
        self.timing: dict[str, float] = {}

    def run(self, name: str, fn: Callable, *args):
        t0 = time.perf_counter()
        out = fn(*args)
        self.timing[name] = time.perf_counter() - t0
        return out


class Pipeline:
    """Camera perception for one camera. ``segmenter`` is any ``Segmenter`` (classical or CNN);
    ``vehicle_detector`` / ``guideline_extractor`` are optional objects with a ``detect`` method."""

    def __init__(
        self,
        config: PipelineConfig,
        segmenter: Segmenter,
        vehicle_detector: VehicleDetector | None = None,
        guideline_extractor: GuidelineExtractor | None = None,
    ):
        self.config = config
        self.segmenter = segmenter
        self.vehicle_detector = vehicle_detector
        self.guideline_extractor = guideline_extractor
        self._clustering = replace(config.clustering, pixel_size=config.bev.m_per_px)
        self._snap = config.clustering.snap_junctions
        if config.refine:  # junctions are snapped after the refit instead
            self._clustering = replace(self._clustering, snap_junctions=False)
        self._geometry_key: tuple | None = None
        self._dilate_kernel = np.ones((5, 5), np.uint8)
        self._below_kernel = np.ones((9, 1), np.uint8)

    def _geometry(self, intrinsics: CameraIntrinsics, mount: Mount) -> tuple[BevWarper, MaskFilter]:
        """BEV warper and mask filter for this camera, rebuilt only when intrinsics or mount change."""
        key = (intrinsics, mount)
        if key != self._geometry_key:
            cfg = self.config
            self._warper = BevWarper(intrinsics, mount, cfg.bev, cfg.warp_method)
            self._filter = MaskFilter(cfg.bev, replace(cfg.mask_filter, origin_xy=(mount.x, mount.y)))
            self._geometry_key = key
        return self._warper, self._filter

    def _on_ground(self, mask, intrinsics: CameraIntrinsics, mount: Mount, depth) -> np.ndarray:
        """uint8 0/255 image of the marking pixels, less those the depth image puts above the ground."""
        marking = cv2.compare(mask, int(SegClass.MARKING), cv2.CMP_EQ)
        rel = self.config.ground_rel
        if rel is None or depth is None or np.shape(depth) != mask.shape:
            return marking
        key = (intrinsics, mount)
        if key != getattr(self, "_ground_key", None):
            g = ground_depth_map(intrinsics, mount)
            self._ground_limit = g * np.float32(1.0 - rel) - np.float32(self.config.ground_abs)
            self._ground_key = key
        x, y, w, h = cv2.boundingRect(marking)
        if w == 0 or h == 0:
            return marking
        # Only the marking pixels can be dropped: the work runs on their bounding box, grown by what the
        # two kernels below reach (2 px around, 8 rows above)
        kr, kc = self._dilate_kernel.shape[0] // 2, self._dilate_kernel.shape[1] // 2
        up = self._below_kernel.shape[0] - 1 + kr
        roi = np.s_[max(0, y - up) : y + h + kr, max(0, x - kc) : x + w + kc]
        d = np.asarray(np.asarray(depth)[roi], dtype=np.float32)
        off = ((d > 0.0) & (d < self._ground_limit[roi])).view(np.uint8)  # NaN / invalid (0) compare False
        drop = off.view(bool).copy()
        # Invalid depth within 2 px of raised pixels counts as raised (the edges of a kerb top); invalid
        # depth elsewhere keeps the pixel.
        invalid = ~((d > 0.0) & np.isfinite(d))
        drop |= invalid & cv2.dilate(off, self._dilate_kernel).view(bool)
        # Ground seen under a car's sill: up to 8 px below a raised pixel of the same column and farther
        # away than it (behind the car's face, so under the car). The segmenter takes that strip for a
        # line along the car's bottom edge; paint in front of the car (nearer than its face) stays.
        raised = np.where(off.view(bool), d, np.float32(np.inf))
        above = cv2.erode(
            raised,
            self._below_kernel,
            anchor=(0, self._below_kernel.shape[0] - 1),
            borderType=cv2.BORDER_CONSTANT,
            borderValue=float("inf"),
        )
        drop |= ~invalid & (above < d - np.float32(self.config.ground_abs))
        marking[roi][drop] = 0
        return marking

    def _vehicles(self, mask, intrinsics, mount, depth) -> tuple[Footprint, ...]:
        if self.vehicle_detector is None:
            return ()
        return tuple(self.vehicle_detector.detect(mask, intrinsics, mount, depth))

    def _guidelines(self, scan) -> tuple[Any, ...]:
        if self.guideline_extractor is None or scan is None:
            return ()
        return tuple(self.guideline_extractor.detect(scan))

    def _cluster(self, fragments: np.ndarray, blobs: np.ndarray) -> list[LineSegment]:
        components = fragment_components(fragments, blobs, self.config.bev)
        return cluster_fragments(fragments, self._clustering, components)

    def _refine(
        self, lines: list[LineSegment], filtered: np.ndarray, camera: tuple | None = None
    ) -> list[LineSegment]:
        """Lines re-fitted on ``filtered``; with the ``camera`` (intrinsics, mount) whose mask was warped,
        each end loses the part of a mask pixel's footprint the warp paints past it (a bird's-eye input
        has no perspective footprint to take off)."""
        if not self.config.refine:
            return lines
        refined = refine_lines(lines, filtered, self.config.bev)
        if camera is not None:
            refined = pull_ends(refined, *camera)
        return snap_junctions(refined, self._clustering) if self._snap else refined

    def _top_down_geometry(self, view: TopDownView, shape: tuple[int, int]) -> tuple[np.ndarray, MaskFilter]:
        key = (view, shape)
        if key != getattr(self, "_td_key", None):
            cfg = self.config
            self._td_affine = view.affine_to_bev(cfg.bev)
            self._td_filter = MaskFilter(cfg.bev, replace(cfg.mask_filter, origin_xy=(0.0, 0.0)))
            self._td_key = key
        return self._td_affine, self._td_filter

    def step_top_down(self, image: np.ndarray, view: TopDownView) -> PerceptionResult:
        """Process one (H,W,3) uint8 RGB bird's-eye image lying on the ground as ``view`` says (module
        doc); ``timing`` has the same stages as :meth:`step`, ``ipm`` being the affine resampling."""
        spec, clock = self.config.bev, _StageClock()
        mask = clock.run("segment", self.segmenter.segment, image)  # 1. per-pixel classes
        if mask.shape != image.shape[:2]:  # a segmenter answering at another size: the view scales with it
            s = image.shape[1] / mask.shape[1]
            view = TopDownView(view.m_per_px * s, (view.origin_px[0] / s, view.origin_px[1] / s), view.yaw)
        affine, mask_filter = self._top_down_geometry(view, mask.shape)
        marking = cv2.compare(mask, int(SegClass.MARKING), cv2.CMP_EQ)
        rows, cols = spec.shape
        bev = clock.run(  # 3. on the ground already: an affine resampling into the BEV
            "ipm",
            cv2.warpAffine,
            marking,
            affine,
            (cols, rows),
            None,
            cv2.INTER_NEAREST,
            cv2.BORDER_CONSTANT,
            0,
        )
        filtered, blobs = clock.run("filter", mask_filter.apply_labelled, bev)  # 4. mask filter
        fragments = clock.run("hough", detect_fragments, filtered, spec, self.config.hough)  # 5. PPHT
        lines = clock.run("cluster", self._cluster, fragments, blobs)  # 6. pose-based line clustering
        lines = clock.run("refine", self._refine, lines, filtered)  # 6b. re-fit on the full-resolution BEV
        clock.timing["total"] = sum(clock.timing.values())
        return PerceptionResult(tuple(lines), (), (), mask, filtered, fragments, clock.timing)

    def step(
        self,
        image: np.ndarray,
        intrinsics: CameraIntrinsics,
        mount: Mount,
        depth: np.ndarray | None = None,
        scan: Any = None,
    ) -> PerceptionResult:
        """Process one (H,W,3) uint8 RGB frame of the camera ``intrinsics`` mounted at ``mount``.

        ``depth`` (H,W) [m] goes to the vehicle detector (with the mask and the unscaled ``intrinsics``),
        ``scan`` to the guideline extractor. A segmenter that returns its mask at another resolution is
        handled (the BEV uses ``intrinsics.scaled``).
        """
        if image.shape[:2] != (intrinsics.height, intrinsics.width):
            raise ValueError(
                f"image is {image.shape[1]}x{image.shape[0]} but the intrinsics are "
                f"{intrinsics.width}x{intrinsics.height}"
            )
        spec, clock = self.config.bev, _StageClock()
        mask = clock.run("segment", self.segmenter.segment, image)  # 1. per-pixel classes
        mask_intr = intrinsics  # the camera as the mask sees it (scaled only if needed: a new key rebuilds)
        if mask.shape != image.shape[:2]:
            mask_intr = intrinsics.scaled(mask.shape[1], mask.shape[0])
        warper, mask_filter = self._geometry(mask_intr, mount)
        footprints = clock.run("vehicles", self._vehicles, mask, intrinsics, mount, depth)  # 2. 3D vehicles
        marking = clock.run("ground", self._on_ground, mask, mask_intr, mount, depth)  # 2b. depth check
        bev = clock.run("ipm", warper.warp, marking)  # 3. IPM
        filtered, blobs = clock.run("filter", mask_filter.apply_labelled, bev)  # 4. mask filter
        fragments = clock.run("hough", detect_fragments, filtered, spec, self.config.hough)  # 5. PPHT
        lines = clock.run("cluster", self._cluster, fragments, blobs)  # 6. pose-based line clustering
        lines = clock.run("refine", self._refine, lines, filtered, (mask_intr, mount))  # 6b. re-fit
        lines = clock.run("colour", paint_colour, lines, image, mask, intrinsics, mount, mask_intr)  # 6c.
        lines = clock.run("ends", mark_seen_ends, lines, mask, mask_intr, mount, spec)  # 6d. ends seen
        guidelines = clock.run("guidelines", self._guidelines, scan)  # 7. laser guidelines
        clock.timing["total"] = sum(clock.timing.values())
        return PerceptionResult(tuple(lines), footprints, guidelines, mask, filtered, fragments, clock.timing)
