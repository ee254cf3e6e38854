"""Held-out camera frames rendered in the twin for scoring perception: patrol poses in generated lots,
the images with their ground truth, and what of the ground truth each frame can see."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import cv2
import numpy as np

from perception.camera import project_points
from perception.geometry import CameraIntrinsics, Mount, Pose2
from perception.types import Footprint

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
    that must be labelled; match_radius [m] for footprints; lot_params: optional function rng -> LotConfig
    (default ``sim.learn.dataset.random_lot_params``); oracle: also score the pipeline fed the
    ground-truth label mask (row "oracle": what IPM, filter, Hough and clustering achieve with perfect
    segmentation)."""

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
    from sim.learn.dataset import random_lot_params
    from sim.sensors.camera import CameraSensor
    from sim.world.appearance import AppearanceConfig, resolve_appearance
    from sim.world.lot import generate_lot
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
        app = resolve_appearance(AppearanceConfig(preset=spec.appearance), lot, rng)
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
                    yield Frame(
                        cam.name,
                        img.image,
                        img.depth,
                        lab.to_seg_classes(),
                        lab,
                        cam.intrinsics,
                        cam.mount,
                        pose,
                        lot,
                        app,
                        lot_seed,
                    )
        finally:
            for cam in sensors:
                cam.close()


# ------------------------------------------------------------------------------------------ visibility
def _in_image(uv: np.ndarray, intr: CameraIntrinsics, margin: float = 1.0) -> np.ndarray:
    return (
        np.isfinite(uv).all(axis=1)
        & (uv[:, 0] >= margin)
        & (uv[:, 0] <= intr.width - 1 - margin)
        & (uv[:, 1] >= margin)
        & (uv[:, 1] <= intr.height - 1 - margin)
    )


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
        inside = (
            (seg[:, 0] >= bev.x_min)
            & (seg[:, 0] <= bev.x_max)
            & (seg[:, 1] >= bev.y_min)
            & (seg[:, 1] <= bev.y_max)
        ).all()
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


def view_interior(frame: Frame, bev, visible_range: float, margin: float = 0.3, px: float = 4.0):
    """Function (K,2) base_link points [m] -> bool: at least ``margin`` inside the BEV box and the range
    crop, and projecting at least ``px`` inside the image (an endpoint there is not the view's cut)."""
    intr, mount = frame.intrinsics, frame.mount

    def inside(xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        ok = (
            (xy[:, 0] >= bev.x_min + margin)
            & (xy[:, 0] <= bev.x_max - margin)
            & (xy[:, 1] >= bev.y_min + margin)
            & (xy[:, 1] <= bev.y_max - margin)
        )
        ok &= np.hypot(xy[:, 0] - mount.x, xy[:, 1] - mount.y) <= visible_range - margin
        return ok & _in_image(project_points(np.c_[xy, np.zeros(len(xy))], intr, mount), intr, px)

    return inside
