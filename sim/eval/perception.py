"""Perception scored against the twin's ground truth (issue 5 item 10, DESIGN.md §9, §12).

:func:`evaluate` renders frames from randomised generated lots (``sim.learn.dataset``'s lot sampling) and
robot poses along the patrol route (:func:`patrol_poses`; *held out*: lot seeds are drawn from
[2^31, 2^32), disjoint from the dataset generator's [0, 2^31)), runs the real
:class:`perception.pipeline.Pipeline` per camera (BEV region from ``robot.stack.pipeline_config_for``)
with each segmenter (classical; CNN when the ONNX model exists) and scores:

* **segmentation**: IoU per ``SegClass``, pooled over all pixels of all frames (intersection / union);
* **lines** (§12 rules via :func:`sim.eval.metrics.marking_metrics`): recall and endpoint error against the
  GT markings *fully visible* in the frame: both centre-line endpoints inside the camera's BEV box and
  within ``visible_range`` of the camera's ground point, all four paint corners inside the image, and
  at least ``visible_fraction`` of the marking's projected paint pixels (wear gaps removed) carrying
  its label (i.e. not occluded). Precision is against every GT marking of the lot. Endpoint error: for
  detected lines matched to a visible marking, each endpoint's distance to the nearest GT endpoint of any
  marking; ``endpoint_error_m`` counts only endpoints not cut by the view (0.3 m inside the BEV box and
  range crop, 4 px inside the image), ``endpoint_error_incl_view_cut_m`` all of them (a line running out
  of view ends at the cut, not at paint);
* **vehicles**: footprints from the monocular mask (``detect_vehicles_mono``) and from RGB-D
  (``detect_vehicles_rgbd`` on the camera's noisy depth, restricted to the mask's vehicle pixels) against
  GT vehicles whose centre is within ``visible_range`` of the camera's ground point, whose 8 box corners
  project inside the image and whose label pixels fill at least half of the projected box hull.
  Nearest detection within ``match_radius``; errors in centre [m], heading [deg] (mod 180°), length and
  width [m];
* **latency**: the pipeline's per-stage wall time [ms] (median, p95); its ``vehicles`` stage is the RGB-D
  detector, ``vehicles_mono`` the monocular one (run after the pipeline on its mask);
* **oracle** (``EvalSpec.oracle``): the same pipeline fed the ground-truth label mask, separating
  segmentation errors from IPM / filter / Hough / clustering errors.

:func:`ipm_pitch` is the thesis' IPM pitch sensitivity analysis: marking position error vs camera pitch
offset and ground distance, analytically (project with the true mount, back-project with the offset
mount) and with the real pipeline on rendered frames (rendered with the true mount, IPM with the offset).

Frames are held in memory only (never written), so no anonymisation is needed here."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from perception.types import Footprint, LineSegment, SegClass
from sim.eval.frames import EvalSpec, render_frames, view_interior, visible_markings, visible_vehicles
from sim.eval.metrics import class_iou, confusion_matrix, marking_metrics


# ------------------------------------------------------------------------------------------ scoring
def endpoint_errors(
    gt: Sequence[np.ndarray],
    lines: Sequence[LineSegment],
    all_ends: np.ndarray | None = None,
    interior: Callable[[np.ndarray], np.ndarray] | None = None,
) -> tuple[list[float], list[float]]:
    """Per §12: for each detected line matched to a GT marking of ``gt`` (``marking_metrics``' gate), the
    distance [m] of each of its endpoints to the nearest GT endpoint (of ``all_ends`` (N,2) if given, else
    of ``gt``). Returns (all matched endpoints, those where ``interior`` (K,2) -> (K,) bool is true: not
    cut by the edge of the view, so expected on a painted end)."""
    from sim.eval.metrics import marking_metrics

    if not gt:
        return [], []
    ends = np.array([p for g in gt for p in g]) if all_ends is None else np.asarray(all_ends, dtype=float)
    every, inner = [], []
    for s in lines:
        seg = np.array([s.p0, s.p1])
        if marking_metrics(gt, [seg])["n_matched_mapped"]:
            err = np.min(np.linalg.norm(seg[:, None] - ends[None], axis=2), axis=1)
            every += err.tolist()
            keep = np.ones(2, bool) if interior is None else interior(seg)
            inner += err[keep].tolist()
    return every, inner


def match_footprints(
    gt: Sequence[Footprint], det: Sequence[Footprint], radius: float
) -> list[tuple[Footprint, Footprint]]:
    """Greedy one-to-one matching by centre distance [m] (closest pairs first) within ``radius``."""
    pairs = sorted((math.dist(g.center, d.center), i, j) for i, g in enumerate(gt) for j, d in enumerate(det))
    used_g, used_d, out = set(), set(), []
    for dist, i, j in pairs:
        if dist > radius:
            break
        if i in used_g or j in used_d:
            continue
        used_g.add(i)
        used_d.add(j)
        out.append((gt[i], det[j]))
    return out


def _stats(xs: Sequence[float], scale: float = 1.0, digits: int = 4) -> dict:
    a = np.asarray(xs, dtype=float) * scale
    if not len(a):
        return {"n": 0, "median": None, "p95": None, "mean": None}
    return {
        "n": int(len(a)),
        "median": round(float(np.median(a)), digits),
        "p95": round(float(np.percentile(a, 95)), digits),
        "mean": round(float(np.mean(a)), digits),
    }


@dataclass
class _VehicleScore:
    gt: int = 0
    matched: int = 0
    detections: int = 0
    false: int = 0
    centre: list = field(default_factory=list)
    heading: list = field(default_factory=list)
    length: list = field(default_factory=list)
    width: list = field(default_factory=list)

    def add(
        self, gt: Sequence[Footprint], all_gt: Sequence[Footprint], det: Sequence[Footprint], radius: float
    ) -> None:
        self.gt += len(gt)
        self.detections += len(det)
        pairs = match_footprints(gt, det, radius)
        self.matched += len(pairs)
        near_any = {id(d) for _, d in match_footprints(all_gt, det, radius)}
        self.false += sum(1 for d in det if id(d) not in near_any)
        for g, d in pairs:
            self.centre.append(math.dist(g.center, d.center))
            dy = (d.yaw - g.yaw + math.pi / 2) % math.pi - math.pi / 2  # boxes are symmetric under 180°
            self.heading.append(abs(math.degrees(dy)))
            self.length.append(abs(d.length - g.length))
            self.width.append(abs(d.width - g.width))

    def result(self) -> dict:
        return {
            "gt_visible": self.gt,
            "matched": self.matched,
            "detections": self.detections,
            "unmatched_detections": self.false,
            "recall": round(self.matched / self.gt, 4) if self.gt else None,
            "centre_error_m": _stats(self.centre),
            "heading_error_deg": _stats(self.heading, digits=2),
            "length_error_m": _stats(self.length),
            "width_error_m": _stats(self.width),
        }


class _SegScore:
    """Pooled IoU, marking line scores, vehicle scores and stage timing of one segmenter."""

    def __init__(self):
        self.cm = np.zeros((len(SegClass), len(SegClass)), np.int64)
        self.gt_len = self.rec_len = self.map_len = self.near_len = 0.0
        self.n_gt = self.n_rec = 0
        self.ends: list[float] = []
        self.ends_inner: list[float] = []
        self.mono, self.rgbd = _VehicleScore(), _VehicleScore()
        self.timing: dict[str, list[float]] = {}

    def add_mask(self, pred: np.ndarray, gt: np.ndarray) -> None:
        self.cm += confusion_matrix(pred, gt)

    def add_lines(self, vis: list, everything: list, lines: Sequence[LineSegment], interior=None) -> None:
        det = [np.array([s.p0, s.p1]) for s in lines]
        r = marking_metrics(vis, det)
        self.gt_len += r["gt_length_m"]
        self.rec_len += r["recovered_length_m"]
        self.n_gt += r["n_gt"]
        self.n_rec += r["n_recovered"]
        p = marking_metrics(everything, det)
        self.map_len += p["mapped_length_m"]
        self.near_len += p["mapped_length_near_gt_m"]
        all_ends = np.array([p for g in everything for p in g]).reshape(-1, 2)
        every, inner = endpoint_errors(vis, lines, all_ends, interior)
        self.ends += every
        self.ends_inner += inner

    def add_timing(self, timing: dict[str, float]) -> None:
        for k, v in timing.items():
            self.timing.setdefault(k, []).append(v)

    def result(self) -> dict:
        iou = {k: (None if v is None else round(v, 4)) for k, v in class_iou(self.cm).items()}
        return {
            "status": "ok",
            "iou": iou,
            "lines": {
                "gt_visible": self.n_gt,
                "recovered": self.n_rec,
                "recall": round(self.rec_len / self.gt_len, 4) if self.gt_len else None,
                "recall_count": round(self.n_rec / self.n_gt, 4) if self.n_gt else None,
                "precision": round(self.near_len / self.map_len, 4) if self.map_len else None,
                "endpoint_error_m": _stats(self.ends_inner),
                "endpoint_error_incl_view_cut_m": _stats(self.ends),
            },
            "vehicles": {"mono": self.mono.result(), "rgbd": self.rgbd.result()},
            "latency_ms": {k: _stats(v, 1e3, 3) for k, v in self.timing.items()},
        }


class _FixedMask:
    """A segmenter returning a precomputed mask (segment once, run IPM with many mounts)."""

    def __init__(self, mask: np.ndarray):
        self.mask = mask

    def segment(self, image: np.ndarray) -> np.ndarray:
        return self.mask


def make_segmenters(model: str = "", threads: int = 1) -> tuple[dict, dict]:
    """({name: segmenter}, {name: status}) for classical and CNN; the CNN is "model missing" when its
    ONNX file does not exist."""
    from perception.segmentation import ClassicalSegmenter
    from robot.stack import DEFAULT_MODEL

    segs, status = {"classical": ClassicalSegmenter()}, {"classical": "ok"}
    path = model or str(DEFAULT_MODEL)
    from pathlib import Path

    if Path(path).is_file():
        from perception.cnn import OnnxSegmenter

        segs["cnn"] = OnnxSegmenter(path, threads=threads)
        status["cnn"] = "ok"
    else:
        status["cnn"] = f"model missing ({path})"
    return segs, status


class _RgbdDetector:
    """The pipeline's vehicle slot: RGB-D footprints restricted to the mask's vehicle pixels."""

    def detect(self, mask, intrinsics, mount, depth):
        from perception.vehicles import detect_vehicles_rgbd

        if depth is None:
            return []
        return detect_vehicles_rgbd(depth, intrinsics, mount, vehicle_mask=(mask == SegClass.VEHICLE))


def evaluate(spec: EvalSpec, progress: Callable[[int, int], None] | None = None, frames=None) -> dict:
    """Run the evaluation; returns one JSON-ready dict (see module doc). ``frames``: score these
    :class:`Frame` objects instead of rendering ``render_frames(spec)``."""
    from perception.pipeline import Pipeline
    from perception.vehicles import detect_vehicles_mono
    from robot.stack import PerceptionConfig, pipeline_config_for

    segs, status = make_segmenters(spec.model, spec.threads)
    oracle = _FixedMask(None)
    if spec.oracle:
        segs["oracle"], status["oracle"] = oracle, "ok"
    scores = {n: _SegScore() for n in segs}
    settings = PerceptionConfig(bev_far=spec.visible_range)
    pipelines: dict[tuple[str, str], Pipeline] = {}
    n_vis_lines = n_vis_veh = 0
    resolution = None
    t0 = time.perf_counter()
    done = 0
    for fr in render_frames(spec) if frames is None else frames:
        cfg = pipeline_config_for(fr.mount, settings)
        resolution = f"{fr.intrinsics.width}x{fr.intrinsics.height}"
        vis, everything = visible_markings(fr, cfg.bev, spec.visible_range, spec.visible_fraction)
        gt_veh = visible_vehicles(fr, spec.visible_range)
        all_veh = [
            Footprint(
                tuple(fr.pose.inverse_transform_points(np.asarray(v.center, float)[None])[0]),
                v.length,
                v.width,
                v.yaw - fr.pose.yaw,
            )
            for v in fr.lot.vehicles
        ]
        interior = view_interior(fr, cfg.bev, spec.visible_range)
        n_vis_lines += len(vis)
        n_vis_veh += len(gt_veh)
        oracle.mask = fr.gt
        for name, seg in segs.items():
            key = (name, fr.camera)
            if key not in pipelines:
                pipelines[key] = Pipeline(cfg, seg, vehicle_detector=_RgbdDetector())
            res = pipelines[key].step(fr.image, fr.intrinsics, fr.mount, fr.depth)
            sc = scores[name]
            sc.add_mask(res.mask, fr.gt)
            sc.add_lines(vis, everything, res.lines, interior)
            sc.rgbd.add(gt_veh, all_veh, res.footprints, spec.match_radius)
            tm = time.perf_counter()
            mono = detect_vehicles_mono(res.mask, fr.intrinsics, fr.mount)
            timing = dict(res.timing, vehicles_mono=time.perf_counter() - tm)
            sc.mono.add(gt_veh, all_veh, mono, spec.match_radius)
            sc.add_timing(timing)
        done += 1
        if progress is not None:
            progress(done, spec.frames)
    out = {
        "appearance": spec.appearance,
        "frames": done,
        "seed": spec.seed,
        "cameras": sorted({k[1] for k in pipelines}),
        "resolution": resolution,
        "visible_markings": n_vis_lines,
        "visible_vehicles": n_vis_veh,
        "rules": {
            "visible_range_m": spec.visible_range,
            "visible_fraction": spec.visible_fraction,
            "footprint_match_radius_m": spec.match_radius,
        },
        "segmenters": {},
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    for name, st in status.items():
        out["segmenters"][name] = scores[name].result() if name in scores else {"status": st}
    return out
