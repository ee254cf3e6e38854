"""Perception scored against the twin's ground truth (issue 5 item 10, DESIGN.md §9, §12).

:func:`evaluate` renders frames from randomised generated lots (``sim.learn.dataset``'s lot sampling) and
robot poses along the patrol route (:func:`patrol_poses`; *held out*: lot seeds are drawn from
[2^31, 2^32), disjoint from the dataset generator's [0, 2^31)), runs the real
:class:`perception.pipeline.Pipeline` per camera (BEV region from ``robot.stack.perception_config_for``)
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

Frames are held in memory only (never written), so no anonymisation is needed here.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Callable, Iterator, Sequence

import cv2
import numpy as np

from perception.camera import pixel_to_ground, project_points
from perception.geometry import CameraIntrinsics, Mount, Pose2
from perception.types import Footprint, LineSegment, SegClass

APPEARANCES = ("default", "hard")
HELD_OUT_SEED_LO = 2**31  # dataset lot seeds are < 2**31 - 1 (sim.learn.dataset.generate)
HELD_OUT_SEED_HI = 2**32


def eval_cameras(depth: bool = True):
    """The patrol's side cameras (``robot.config.PATROL_CAMERAS``), with depth on for the RGB-D detector."""
    from robot.config import PATROL_CAMERAS

    return tuple(c.model_copy(update={"depth": depth}) for c in PATROL_CAMERAS)


@dataclass(frozen=True)
class EvalSpec:
    """frames: camera images to score (each pose renders every camera); appearance: default | hard;
    seed; frames_per_lot: camera images per generated lot; model: ONNX path ("" = shipped model);
    threads: onnxruntime threads; visible_range [m]; visible_fraction: share of a marking's paint pixels
    that must be labelled; match_radius [m] for footprints; lot_params: optional function rng -> LotParams
    (default ``sim.learn.dataset.random_lot_params``); oracle: also score the pipeline fed the ground-truth label
    mask (row "oracle": what IPM, filter, Hough and clustering achieve with perfect segmentation)."""

    frames: int = 40
    appearance: str = "default"
    seed: int = 0
    frames_per_lot: int = 10
    model: str = ""
    threads: int = 1
    visible_range: float = 8.0
    visible_fraction: float = 0.8
    match_radius: float = 2.0
    lot_params: Callable | None = None
    oracle: bool = True

    def __post_init__(self):
        if self.appearance not in APPEARANCES:
            raise ValueError(f"appearance must be one of {APPEARANCES}, got {self.appearance!r}")
        if self.frames < 1 or self.frames_per_lot < 1:
            raise ValueError("frames and frames_per_lot must be >= 1")


@dataclass(frozen=True, eq=False)
class Frame:
    """One rendered camera image with its ground truth. pose: base_link in the world [m, rad];
    gt: (H,W) uint8 SegClass; label: the camera's ``LabelImage``; depth [m] or None; lot_seed: the
    generated lot's seed (held out: >= ``HELD_OUT_SEED_LO``)."""

    camera: str
    image: np.ndarray
    depth: np.ndarray | None
    gt: np.ndarray
    label: object
    intrinsics: CameraIntrinsics
    mount: Mount
    pose: Pose2
    lot: object
    appearance: object
    lot_seed: int = -1


def _chassis_pose(data) -> Pose2:
    body = data.body("spr/chassis")
    rot = body.xmat.reshape(3, 3)
    return Pose2(float(body.xpos[0]), float(body.xpos[1]), float(math.atan2(rot[1, 0], rot[0, 0])))


def patrol_poses(lot, n: int, rng: np.random.Generator) -> list[tuple[float, float, float]]:
    """n robot poses (x, y, yaw) [m, rad] as on patrol: a uniformly drawn point along the route (arc
    length), 0.4 m (1σ) across it, heading along it ± 0.15 rad (1σ), clear of vehicles and structure by
    0.8 m (``sim.learn.dataset``'s poses turn a forward camera towards the stalls, which points the patrol's
    side cameras along the aisle)."""
    route = np.asarray(lot.route, dtype=float)
    seg = np.roll(route, -1, axis=0) - route
    seg_len = np.linalg.norm(seg, axis=1)
    cum = np.r_[0.0, np.cumsum(seg_len)]
    from sim.learn.dataset import clearance_check

    clear = clearance_check(lot)

    out, tries = [], 0
    while len(out) < n and tries < 200 * n:
        tries += 1
        s = rng.uniform(0.0, cum[-1])
        k = min(int(np.searchsorted(cum, s, side="right")) - 1, len(route) - 1)
        heading = math.atan2(seg[k, 1], seg[k, 0])
        normal = np.array([-math.sin(heading), math.cos(heading)])
        p = route[k] + (s - cum[k]) / max(seg_len[k], 1e-9) * seg[k] + normal * rng.normal(0.0, 0.4)
        yaw = heading + rng.normal(0.0, 0.15)
        if clear(p) and clear(p + 0.9 * np.array([math.cos(yaw), math.sin(yaw)])):
            out.append((float(p[0]), float(p[1]), float(math.atan2(math.sin(yaw), math.cos(yaw)))))
    return out


def render_frames(spec: EvalSpec, cameras=None) -> Iterator[Frame]:
    """Yield ``spec.frames`` frames from held-out generated lots (deterministic for ``spec.seed``)."""
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")
    import mujoco

    from robot.config import RobotConfig
    from sim.world.appearance import AppearanceParams, resolve_appearance
    from sim.learn.dataset import random_lot_params
    from sim.world.lot import generate_lot
    from sim.sensors.camera import CameraSensor
    from sim.world.mjcf import world_spec

    cams = tuple(cameras or eval_cameras())
    base = RobotConfig()
    cfg = base.model_copy(update={"sensors": base.sensors.model_copy(update={"cameras": cams})})
    root = np.random.default_rng(spec.seed)
    made = lots = 0
    while made < spec.frames:
        if lots >= 10 + 5 * math.ceil(spec.frames / spec.frames_per_lot):
            raise RuntimeError(f"only {made} of {spec.frames} frames after {lots} lots: no clear robot poses")
        lots += 1
        lot_seed = int(root.integers(HELD_OUT_SEED_LO, HELD_OUT_SEED_HI))
        rng = np.random.default_rng(lot_seed)
        params = (spec.lot_params or random_lot_params)(rng)
        lot = generate_lot(params, rng)
        app = resolve_appearance(AppearanceParams(preset=spec.appearance), lot, rng)
        model = world_spec(lot, app, cfg).compile()
        data = mujoco.MjData(model)
        qa = int(model.jnt_qposadr[model.joint("spr/root").id])
        sensors = [CameraSensor(model, c, rng, shadows=app.shadows) for c in cams]
        try:
            n_poses = math.ceil(min(spec.frames_per_lot, spec.frames - made) / len(cams))
            for x, y, yaw in patrol_poses(lot, n_poses, rng):
                data.qpos[qa : qa + 3] = (x, y, data.qpos[qa + 2])
                data.qpos[qa + 3 : qa + 7] = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
                mujoco.mj_forward(model, data)
                pose = _chassis_pose(data)
                for cam in sensors:
                    if made >= spec.frames:
                        break
                    img = cam.sample(model, data, 0.0)
                    lab = cam.label_image(model, data)
                    made += 1
                    yield Frame(cam.name, img.image, img.depth, lab.to_seg_classes(), lab, cam.intrinsics,
                                cam.mount, pose, lot, app, lot_seed)
        finally:
            for cam in sensors:
                cam.close()


# ------------------------------------------------------------------------------------------ visibility
def _in_image(uv: np.ndarray, intr: CameraIntrinsics, margin: float = 1.0) -> np.ndarray:
    return (np.isfinite(uv).all(axis=1) & (uv[:, 0] >= margin) & (uv[:, 0] <= intr.width - 1 - margin)
            & (uv[:, 1] >= margin) & (uv[:, 1] <= intr.height - 1 - margin))


def _rect(p0: np.ndarray, p1: np.ndarray, width: float) -> np.ndarray:
    u = (p1 - p0) / max(float(np.linalg.norm(p1 - p0)), 1e-9)
    n = np.array([-u[1], u[0]]) * width / 2
    return np.array([p0 + n, p1 + n, p1 - n, p0 - n])


def _label_pixels(label, name: str) -> int:
    return int(label.mask(name).sum())


def visible_markings(
    frame: Frame, bev, visible_range: float = 8.0, visible_fraction: float = 0.8
) -> tuple[list, list]:
    """(fully visible, all) GT marking centre lines as (2,2) arrays [m] in ``base_link`` (see module doc)."""
    from sim.world.mjcf import MARKING_TOP, marking_pieces

    intr, mount, pose = frame.intrinsics, frame.mount, frame.pose
    pieces: dict[str, list] = {}
    for name, a, b, w, _ in marking_pieces(frame.lot, frame.appearance):
        pieces.setdefault(name.split("/")[1], []).append((a, b, w))
    vis, everything = [], []
    cam_xy = np.array([mount.x, mount.y])
    for m in frame.lot.markings:
        seg = pose.inverse_transform_points(np.array([m.p0, m.p1], dtype=float))
        everything.append(seg)
        inside = ((seg[:, 0] >= bev.x_min) & (seg[:, 0] <= bev.x_max) & (seg[:, 1] >= bev.y_min)
                  & (seg[:, 1] <= bev.y_max)).all()
        if not inside or np.linalg.norm(seg - cam_xy, axis=1).max() > visible_range:
            continue
        corners = np.c_[_rect(seg[0], seg[1], m.width), np.full(4, MARKING_TOP)]
        if not _in_image(project_points(corners, intr, mount), intr).all():
            continue
        canvas = np.zeros((intr.height, intr.width), np.uint8)
        for a, b, w in pieces.get(m.id, ()):
            ab = pose.inverse_transform_points(np.array([a, b], dtype=float))
            uv = project_points(np.c_[_rect(ab[0], ab[1], w), np.full(4, MARKING_TOP)], intr, mount)
            cv2.fillPoly(canvas, [np.round(uv * 16).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=4)
        expected = int(canvas.sum())
        if expected > 0 and _label_pixels(frame.label, f"marking/{m.id}") >= visible_fraction * expected:
            vis.append(seg)
    return vis, everything


def visible_endpoints(frame: Frame, bev, visible_range: float = 8.0) -> np.ndarray:
    """(N,2) [m] ``base_link`` centre-line endpoints of GT markings inside the BEV box, within
    ``visible_range`` of the camera's ground point, projected inside the image and labelled as that
    marking within 2 px (not occluded, not worn away)."""
    intr, mount, pose = frame.intrinsics, frame.mount, frame.pose
    lab = frame.label
    ids = {n: i for i, n in lab.instance_names.items()}
    out = []
    for m in frame.lot.markings:
        inst = ids.get(f"marking/{m.id}")
        if inst is None:
            continue
        seg = pose.inverse_transform_points(np.array([m.p0, m.p1], dtype=float))
        uv = project_points(np.c_[seg, np.zeros(2)], intr, mount)
        ok = _in_image(uv, intr, 3.0)
        for p, q, good in zip(seg, uv, ok):
            if not good or not (bev.x_min <= p[0] <= bev.x_max and bev.y_min <= p[1] <= bev.y_max):
                continue
            if math.hypot(p[0] - mount.x, p[1] - mount.y) > visible_range:
                continue
            u, v = int(round(q[0])), int(round(q[1]))
            if (lab.instances[v - 2 : v + 3, u - 2 : u + 3] == inst).any():
                out.append(p)
    return np.array(out, dtype=float).reshape(-1, 2)


def visible_vehicles(frame: Frame, visible_range: float = 8.0, min_fill: float = 0.5) -> list[Footprint]:
    """GT vehicle footprints in ``base_link`` that the camera sees whole (see module doc)."""
    intr, mount, pose = frame.intrinsics, frame.mount, frame.pose
    out = []
    for v in frame.lot.vehicles:
        c = pose.inverse_transform_points(np.asarray(v.center, dtype=float)[None])[0]
        if math.hypot(c[0] - mount.x, c[1] - mount.y) > visible_range:
            continue
        fp = Footprint((float(c[0]), float(c[1])), v.length, v.width, float(v.yaw - pose.yaw))
        xy = fp.corners()
        box = np.r_[np.c_[xy, np.zeros(4)], np.c_[xy, np.full(4, v.height)]]
        uv = project_points(box, intr, mount)
        if not _in_image(uv, intr).all():
            continue
        hull = cv2.convexHull(uv.astype(np.float32))
        if _label_pixels(frame.label, f"vehicle/{v.id}") >= min_fill * cv2.contourArea(hull):
            out.append(fp)
    return out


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


def view_interior(frame: Frame, bev, visible_range: float, margin: float = 0.3, px: float = 4.0):
    """Function (K,2) base_link points [m] -> bool: at least ``margin`` inside the BEV box and the range
    crop, and projecting at least ``px`` inside the image (an endpoint there is not the view's cut)."""
    intr, mount = frame.intrinsics, frame.mount

    def inside(xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        ok = ((xy[:, 0] >= bev.x_min + margin) & (xy[:, 0] <= bev.x_max - margin)
              & (xy[:, 1] >= bev.y_min + margin) & (xy[:, 1] <= bev.y_max - margin))
        ok &= np.hypot(xy[:, 0] - mount.x, xy[:, 1] - mount.y) <= visible_range - margin
        return ok & _in_image(project_points(np.c_[xy, np.zeros(len(xy))], intr, mount), intr, px)

    return inside


def match_footprints(
    gt: Sequence[Footprint], det: Sequence[Footprint], radius: float
) -> list[tuple[Footprint, Footprint]]:
    """Greedy one-to-one matching by centre distance [m] (closest pairs first) within ``radius``."""
    pairs = sorted(
        (math.dist(g.center, d.center), i, j) for i, g in enumerate(gt) for j, d in enumerate(det)
    )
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
    return {"n": int(len(a)), "median": round(float(np.median(a)), digits),
            "p95": round(float(np.percentile(a, 95)), digits), "mean": round(float(np.mean(a)), digits)}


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

    def add(self, gt: Sequence[Footprint], all_gt: Sequence[Footprint], det: Sequence[Footprint],
            radius: float) -> None:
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
            "gt_visible": self.gt, "matched": self.matched, "detections": self.detections,
            "unmatched_detections": self.false,
            "recall": round(self.matched / self.gt, 4) if self.gt else None,
            "centre_error_m": _stats(self.centre), "heading_error_deg": _stats(self.heading, digits=2),
            "length_error_m": _stats(self.length), "width_error_m": _stats(self.width),
        }


class _SegScore:
    """Pooled IoU, marking line scores, vehicle scores and stage timing of one segmenter."""

    def __init__(self):
        n = len(SegClass)
        self.inter, self.union = np.zeros(n, np.int64), np.zeros(n, np.int64)
        self.gt_len = self.rec_len = self.map_len = self.near_len = 0.0
        self.n_gt = self.n_rec = 0
        self.ends: list[float] = []
        self.ends_inner: list[float] = []
        self.mono, self.rgbd = _VehicleScore(), _VehicleScore()
        self.timing: dict[str, list[float]] = {}

    def add_mask(self, pred: np.ndarray, gt: np.ndarray) -> None:
        for c in SegClass:
            p, g = pred == c, gt == c
            self.inter[c] += int(np.count_nonzero(p & g))
            self.union[c] += int(np.count_nonzero(p | g))

    def add_lines(self, vis: list, everything: list, lines: Sequence[LineSegment], interior=None) -> None:
        from sim.eval.metrics import marking_metrics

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
        iou = {c.name.lower(): (round(float(self.inter[c] / self.union[c]), 4) if self.union[c] else None)
               for c in SegClass}
        return {
            "status": "ok",
            "iou": iou,
            "lines": {
                "gt_visible": self.n_gt, "recovered": self.n_rec,
                "recall": round(self.rec_len / self.gt_len, 4) if self.gt_len else None,
                "recall_count": round(self.n_rec / self.n_gt, 4) if self.n_gt else None,
                "precision": round(self.near_len / self.map_len, 4) if self.map_len else None,
                "endpoint_error_m": _stats(self.ends_inner),
                "endpoint_error_incl_view_cut_m": _stats(self.ends),
            },
            "vehicles": {"mono": self.mono.result(), "rgbd": self.rgbd.result()},
            "latency_ms": {k: _stats(v, 1e3, 3) for k, v in self.timing.items()},
        }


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
    from robot.stack import PerceptionSettings, perception_config_for

    segs, status = make_segmenters(spec.model, spec.threads)
    oracle = _FixedMask(None)
    if spec.oracle:
        segs["oracle"], status["oracle"] = oracle, "ok"
    scores = {n: _SegScore() for n in segs}
    settings = PerceptionSettings(bev_far=spec.visible_range)
    pipelines: dict[tuple[str, str], Pipeline] = {}
    n_vis_lines = n_vis_veh = 0
    resolution = None
    t0 = time.perf_counter()
    done = 0
    for fr in render_frames(spec) if frames is None else frames:
        cfg = perception_config_for(fr.mount, settings)
        resolution = f"{fr.intrinsics.width}x{fr.intrinsics.height}"
        vis, everything = visible_markings(fr, cfg.bev, spec.visible_range, spec.visible_fraction)
        gt_veh = visible_vehicles(fr, spec.visible_range)
        all_veh = [
            Footprint(tuple(fr.pose.inverse_transform_points(np.asarray(v.center, float)[None])[0]), v.length,
                      v.width, v.yaw - fr.pose.yaw)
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
        "rules": {"visible_range_m": spec.visible_range, "visible_fraction": spec.visible_fraction,
                  "footprint_match_radius_m": spec.match_radius},
        "segmenters": {},
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    for name, st in status.items():
        out["segmenters"][name] = scores[name].result() if name in scores else {"status": st}
    return out


# ------------------------------------------------------------------------------------------ IPM pitch
def pitch_error_analytic(mount: Mount, intr: CameraIntrinsics, offset_deg: float, distances: Sequence[float],
                         lateral: float = 0.0) -> np.ndarray:
    """Ground position error [m] of points ``distances`` [m] ahead of the camera's ground point (and
    ``lateral`` [m] to its left) when IPM uses a mount pitched ``offset_deg`` more than the true one; NaN
    where the point is off the image or the offset ray misses the ground."""
    c, s = math.cos(mount.yaw), math.sin(mount.yaw)
    d = np.asarray(distances, dtype=float)
    pts = np.c_[mount.x + c * d - s * lateral, mount.y + s * d + c * lateral, np.zeros(len(d))]
    uv = project_points(pts, intr, mount)
    uv[~_in_image(uv, intr, 0.0)] = np.nan
    off = replace(mount, pitch=mount.pitch + math.radians(offset_deg))
    xy = pixel_to_ground(uv, intr, off)
    return np.linalg.norm(xy - pts[:, :2], axis=1)


def pitch_error_closed_form(height: float, offset_deg: float, distances: Sequence[float]) -> np.ndarray:
    """|h / tan(atan(h/d) + δ) − d| [m] along the camera's centre column (no roll); NaN past the
    horizon."""
    d = np.asarray(distances, dtype=float)
    ang = np.arctan2(height, d) + math.radians(offset_deg)
    with np.errstate(divide="ignore", invalid="ignore"):
        est = np.where(ang > 1e-6, height / np.tan(ang), np.nan)
    return np.abs(est - d)


@dataclass(frozen=True)
class PitchSpec:
    """offsets_deg: pitch offsets; distances: bin edges [m] from the camera's ground point; frames and
    seed for the rendered part (default appearance); segmenter: classical | cnn | gt (the label mask)."""

    offsets_deg: tuple[float, ...] = (-3.0, -2.0, -1.0, -0.5, 0.0, 0.5, 1.0, 2.0, 3.0)
    distances: tuple[float, ...] = (1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0)
    frames: int = 20
    seed: int = 0
    segmenter: str = "classical"
    model: str = ""
    match_radius: float = 0.15


class _FixedMask:
    """A segmenter returning a precomputed mask (segment once, run IPM with many mounts)."""

    def __init__(self, mask: np.ndarray):
        self.mask = mask

    def segment(self, image: np.ndarray) -> np.ndarray:
        return self.mask


def ipm_pitch(spec: PitchSpec, progress: Callable[[int, int], None] | None = None, frames=None) -> dict:
    """Marking position error vs pitch offset and distance: analytic and rendered (see module doc).

    Rendered: each frame is segmented once; the pipeline runs with the mount pitched by each offset. A
    detected line endpoint is tied to a visible GT marking endpoint (:func:`visible_endpoints`) by
    re-projecting it to the image with the offset mount and back to the ground with the true mount (within
    ``match_radius``); its error is its distance from that GT endpoint, binned by the GT endpoint's
    distance from the camera. ``analytic_same_points``: the pure camera-model error of the same points.
    ``frames``: use these :class:`Frame` objects instead of rendering ``spec.frames`` new ones.
    """
    from perception.pipeline import Pipeline
    from robot.stack import PerceptionSettings, perception_config_for

    edges = np.asarray(spec.distances, dtype=float)
    mids = list(edges)
    cams = eval_cameras(depth=False)
    mount0, intr0 = cams[0].mount.to_mount(), cams[0].intrinsics()
    analytic = {
        f"{o:+.1f}": {
            "centre": [None if not np.isfinite(e) else round(float(e), 4)
                       for e in pitch_error_analytic(mount0, intr0, o, mids)],
            "closed_form": [None if not np.isfinite(e) else round(float(e), 4)
                            for e in pitch_error_closed_form(mount0.z, o, mids)],
        }
        for o in spec.offsets_deg
    }
    seg = None
    if spec.segmenter != "gt":
        segs, status = make_segmenters(spec.model)
        if spec.segmenter not in segs:
            raise ValueError(f"segmenter {spec.segmenter!r}: {status.get(spec.segmenter, 'unknown')}")
        seg = segs[spec.segmenter]
    settings = PerceptionSettings()
    errs = {o: [[] for _ in edges] for o in spec.offsets_deg}
    model_errs = {o: [[] for _ in edges] for o in spec.offsets_deg}
    found = {o: np.zeros(len(edges), np.int64) for o in spec.offsets_deg}
    total = np.zeros(len(edges), np.int64)
    dist_sum = np.zeros(len(edges))
    ev = EvalSpec(frames=spec.frames, appearance="default", seed=spec.seed)
    done = 0
    for fr in render_frames(ev, cams) if frames is None else frames:
        cfg = perception_config_for(fr.mount, settings)
        gt_ends = visible_endpoints(fr, cfg.bev)
        mask = fr.gt if seg is None else seg.segment(fr.image)
        cam_xy = np.array([fr.mount.x, fr.mount.y])
        gt_dist = np.linalg.norm(gt_ends - cam_xy, axis=1)
        bins = np.clip(np.searchsorted(edges, gt_dist), 0, len(edges) - 1)
        np.add.at(total, bins, 1)
        np.add.at(dist_sum, bins, gt_dist)
        for o in spec.offsets_deg:
            off = replace(fr.mount, pitch=fr.mount.pitch + math.radians(o))
            res = Pipeline(cfg, _FixedMask(mask)).step(fr.image, fr.intrinsics, off)
            if not len(res.lines) or not len(gt_ends):
                continue
            ends = np.array([p for s in res.lines for p in (s.p0, s.p1)])
            uv = project_points(np.c_[ends, np.zeros(len(ends))], fr.intrinsics, off)
            back = pixel_to_ground(uv, fr.intrinsics, fr.mount)
            dist = np.linalg.norm(back[:, None] - gt_ends[None], axis=2)
            dist[~np.isfinite(dist)] = np.inf
            # the same GT points through the pure camera model: project with the true mount, IPM with the
            # offset one
            gt_uv = project_points(np.c_[gt_ends, np.zeros(len(gt_ends))], fr.intrinsics, fr.mount)
            ideal = pixel_to_ground(gt_uv, fr.intrinsics, off)
            taken = set()
            for k in np.argsort(dist.min(axis=1)):
                j = int(np.argmin(dist[k]))
                if dist[k, j] > spec.match_radius or j in taken:
                    continue
                taken.add(j)
                errs[o][bins[j]].append(float(np.linalg.norm(ends[k] - gt_ends[j])))
                model_errs[o][bins[j]].append(float(np.linalg.norm(ideal[j] - gt_ends[j])))
                found[o][bins[j]] += 1
        done += 1
        if progress is not None:
            progress(done, spec.frames)
    rendered = {
        f"{o:+.1f}": {
            "median": [round(float(np.median(e)), 4) if e else None for e in errs[o]],
            "analytic_same_points": [round(float(np.median(e)), 4) if e else None for e in model_errs[o]],
            "n": [len(e) for e in errs[o]],
            "found": [round(float(found[o][i] / total[i]), 3) if total[i] else None
                      for i in range(len(edges))],
        }
        for o in spec.offsets_deg
    }
    return {
        "camera": {"name": cams[0].name, "height_m": mount0.z,
                   "pitch_deg": round(math.degrees(mount0.pitch), 2),
                   "resolution": f"{intr0.width}x{intr0.height}", "hfov_deg": cams[0].hfov_deg},
        "segmenter": spec.segmenter,
        "frames": done,
        "distances_m": list(map(float, edges)),
        "distance_bins": "rendered: GT endpoint distance d from the camera ground point, "
                         "bin = first edge >= d",
        "gt_endpoints_per_bin": total.tolist(),
        "mean_distance_m": [round(float(dist_sum[i] / total[i]), 3) if total[i] else None
                            for i in range(len(edges))],
        "analytic": analytic,
        "rendered": rendered,
    }


def plot_ipm_pitch(result: dict, path) -> None:
    """Error [m] vs distance [m], one curve per pitch offset: analytic lines, rendered markers."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = result["distances_m"]
    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=120)
    cmap = plt.get_cmap("coolwarm")
    keys = list(result["analytic"])
    for i, k in enumerate(keys):
        col = cmap(i / max(1, len(keys) - 1))
        a = [np.nan if v is None else v for v in result["analytic"][k]["centre"]]
        ax.plot(d, a, "-", color=col, label=f"{k}°")
        r = [np.nan if v is None else v for v in result["rendered"][k]["median"]]
        x = [np.nan if v is None else v for v in result["mean_distance_m"]]
        ax.plot(x, r, "o", color=col, ms=4)
    ax.set_yscale("symlog", linthresh=0.01)
    ax.set_xlabel("distance from the camera's ground point [m]")
    ax.set_ylabel("marking position error [m]")
    cam = result["camera"]
    ax.set_title(f"IPM pitch sensitivity (h = {cam['height_m']} m, pitch {cam['pitch_deg']}°): "
                 "lines analytic, dots rendered", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(title="pitch offset", fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(str(path))
    plt.close(fig)
