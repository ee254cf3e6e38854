"""Segmentation training data rendered by the twin: RGB + label pairs from randomised lots and poses.

:func:`generate` draws a lot (:func:`random_lot_params` → ``sim.world.lot.generate_lot``), its appearance
(``default`` / ``hard`` preset, or alternating per lot with ``mixed``), builds the MuJoCo world with the
robot (``sim.world.mjcf.world_spec``), then places the robot at random poses near the patrol route (heading
along the route or turned towards the stalls, with position and heading noise, clear of vehicles) and
renders the robot's camera (``sim.sensors.camera.CameraSensor``: RGB with sensor noise, and the
ground-truth label image converted to :class:`perception.types.SegClass`).

Before anything is written, plates are blurred (:mod:`perception.anonymize`): the sim's own plate boxes
(from the segmentation render of the ``vehicle/<id>/plate/*`` geoms) and the detector's boxes; the
detector's score against the known boxes is stored in ``meta.json``.

Layout of the output folder: ``images/NNNNN.png`` (RGB), ``labels/NNNNN.png`` (uint8 SegClass, same
size), ``meta.json`` (settings, per-frame lot seed / appearance / pose / plate boxes, plate score).
Frames are stored at ``size`` (default the CNN input 320×240, downsampled from the camera's resolution
with an area filter; labels by per-pixel class majority) or at the camera resolution (``size=None``,
for held-out evaluation at full resolution). Deterministic for a seed.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from perception.types import SegClass

APPEARANCES = ("default", "hard", "mixed")
CAMERA_SETS = ("front", "patrol", "all")  # robot's configured cameras | scenario side pair | both
LAYOUTS = ("perpendicular", "angled", "parallel", "cluster2x2", "mixed")


@dataclass(frozen=True)
class DatasetSpec:
    """frames: how many pairs; appearance: default | hard | mixed; size: (W, H) [px] stored, or None for
    the camera resolution; seed; frames_per_lot: poses rendered in each generated lot."""

    frames: int
    appearance: str = "mixed"
    size: tuple[int, int] | None = (320, 240)
    seed: int = 0
    frames_per_lot: int = 20
    cameras: str = "front"

    def __post_init__(self):
        if self.cameras not in CAMERA_SETS:
            raise ValueError(f"cameras must be one of {CAMERA_SETS}, got {self.cameras!r}")
        if self.appearance not in APPEARANCES:
            raise ValueError(f"appearance must be one of {APPEARANCES}, got {self.appearance!r}")
        if self.frames < 1 or self.frames_per_lot < 1:
            raise ValueError("frames and frames_per_lot must be >= 1")


def random_lot_params(rng: np.random.Generator):
    """A varied, feasible ``sim.world.lot.LotConfig``: layout, rows, stall size, line width/colour, double
    lines, occupancy, structure."""
    from sim.world.lot import LotConfig

    for _ in range(50):
        layout = str(rng.choice(LAYOUTS))
        kw = dict(
            layout=layout,
            rows=int(rng.integers(2, 5)),
            spots_per_row=int(rng.integers(5, 11)),
            stall_width=float(rng.uniform(2.5, 2.8)),
            stall_length=float(rng.uniform(5.0, 5.8)),
            angle_deg=float(rng.choice([45.0, 60.0])),
            line_width=float(rng.uniform(0.10, 0.15)),
            line_color=str(rng.choice(["white", "yellow"], p=[0.75, 0.25])),
            double_lines=bool(rng.random() < 0.2),
            end_lines=bool(rng.random() < 0.8),
            back_lines=bool(rng.random() < 0.8),
            aisle_width=float(rng.uniform(6.0, 7.3)),
            occupancy=float(rng.uniform(0.2, 0.9)),
            buildings=int(rng.integers(0, 4)),
            trees=bool(rng.random() < 0.4),
        )
        try:
            return LotConfig(**kw)
        except ValueError:
            continue
    return LotConfig()


def clearance_check(lot, margin: float = 0.8):
    """``clear(p)``: True when the ground point p (x, y) [m] is at least ``margin`` outside every vehicle
    and structure of ``lot`` (where a robot pose may be sampled)."""
    boxes = [
        (np.asarray(v.center, float), v.yaw, v.length / 2 + margin, v.width / 2 + margin)
        for v in lot.vehicles
    ]
    boxes += [
        (np.asarray(s.center, float), s.yaw, s.size[0] / 2 + margin, s.size[1] / 2 + margin)
        for s in lot.statics
    ]

    def clear(p) -> bool:
        for c, yaw, hl, hw in boxes:
            d = np.asarray(p, float) - c
            ca, sa = math.cos(yaw), math.sin(yaw)
            if abs(ca * d[0] + sa * d[1]) < hl and abs(-sa * d[0] + ca * d[1]) < hw:
                return False
        return True

    return clear


def _poses(
    lot, n: int, rng: np.random.Generator, turn_prob: float = 0.55, random_prob: float = 0.0
) -> list[tuple[float, float, float]]:
    """n robot poses (x, y, yaw) near the route, clear of vehicles and structure by ~0.8 m: heading along
    the route (± noise), turned towards the stalls with ``turn_prob``, or any heading with
    ``random_prob``."""
    route = np.asarray(lot.route, dtype=float)
    clear = clearance_check(lot)

    out = []
    tries = 0
    while len(out) < n and tries < 200 * n:
        tries += 1
        k = int(rng.integers(0, len(route)))
        t = route[(k + 1) % len(route)] - route[k - 1]
        heading = math.atan2(t[1], t[0])
        normal = np.array([-math.sin(heading), math.cos(heading)])
        p = route[k] + normal * rng.normal(0.0, 0.4)
        u = rng.random()
        if u < random_prob:
            yaw = float(rng.uniform(-math.pi, math.pi))
        elif u < random_prob + turn_prob:  # turned towards the stalls: most of the paint is there
            yaw = heading + float(rng.choice([-1.0, 1.0])) * math.pi / 2 + rng.normal(0.0, 0.35)
        else:
            yaw = heading + rng.normal(0.0, 0.3)
        front = p + 0.9 * np.array([math.cos(yaw), math.sin(yaw)])
        if clear(p) and clear(front):
            out.append((float(p[0]), float(p[1]), float(math.atan2(math.sin(yaw), math.cos(yaw)))))
    return out


def downsample_labels(lab: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Per-pixel class majority when shrinking an H×W SegClass image to (W, H) ``size`` (ties go to
    MARKING, then to the lower class id)."""
    if lab.shape[::-1] == tuple(size):
        return lab.copy()
    onehot = (lab[..., None] == np.arange(len(SegClass), dtype=lab.dtype)).astype(np.float32)
    onehot[..., SegClass.MARKING] *= 1.001
    small = cv2.resize(onehot, tuple(size), interpolation=cv2.INTER_AREA)
    return np.argmax(small, axis=2).astype(np.uint8)


def plate_boxes(seg: np.ndarray, plate_geoms: np.ndarray) -> list[tuple[int, int, int, int]]:
    """(x, y, w, h) [px] boxes of the visible plate geoms in a MuJoCo segmentation render (H×W×2)."""
    ids = seg[..., 0]
    is_geom = seg[..., 1] == 5  # mjOBJ_GEOM
    out = []
    for g in plate_geoms:
        m = ((ids == g) & is_geom).astype(np.uint8)
        if m.any():
            x, y, w, h = cv2.boundingRect(m)
            out.append((int(x), int(y), int(w), int(h)))
    return out


def generate(
    spec: DatasetSpec,
    out: Path,
    progress: Callable[[int, int], None] | None = None,
    robot_cfg=None,
) -> dict:
    """Render ``spec.frames`` pairs into ``out`` (created; must not hold a dataset already); returns
    the meta dict also written as ``meta.json``."""
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")  # headless CPU rendering (DESIGN.md §15)
    import mujoco

    from perception.anonymize import Anonymizer, evaluate_boxes
    from robot.config import RobotConfig
    from sim.sensors.camera import CameraSensor
    from sim.sensors.labels import LabelMapper
    from sim.world.appearance import AppearanceConfig, resolve_appearance
    from sim.world.lot import generate_lot
    from sim.world.mjcf import world_spec

    out = Path(out)
    if (out / "meta.json").exists():
        raise FileExistsError(f"{out}: already holds a dataset (meta.json); choose another --out")
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "labels").mkdir(parents=True, exist_ok=True)
    from robot.config import PATROL_CAMERAS, CameraConfig, SensorsConfig

    cfg = robot_cfg or RobotConfig(sensors=SensorsConfig(cameras=(CameraConfig(),)))  # the forward camera
    if spec.cameras != "front":
        extra = tuple(c for c in PATROL_CAMERAS if c.name not in {k.name for k in cfg.sensors.cameras})
        cams = (*cfg.sensors.cameras, *extra) if spec.cameras == "all" else PATROL_CAMERAS
        cfg = cfg.model_copy(update={"sensors": cfg.sensors.model_copy(update={"cameras": cams})})
    cam_cfgs = list(cfg.sensors.cameras) if spec.cameras != "front" else [cfg.sensors.cameras[0]]
    pose_kw = dict(turn_prob=0.55) if spec.cameras == "front" else dict(turn_prob=0.1, random_prob=0.2)
    root = np.random.default_rng(spec.seed)
    anonymizer = Anonymizer(cascades=())
    frames: list[dict] = []
    plate_tp = plate_fp = plate_fn = 0
    covered: list[float] = []
    lot_k = 0
    while len(frames) < spec.frames:
        if lot_k >= 10 + 5 * math.ceil(spec.frames / spec.frames_per_lot):
            raise RuntimeError(
                f"only {len(frames)} of {spec.frames} frames after {lot_k} lots: no clear robot poses"
            )
        lot_seed = int(root.integers(0, 2**31 - 1))
        rng = np.random.default_rng(lot_seed)
        app_name = spec.appearance if spec.appearance != "mixed" else ("default", "hard")[lot_k % 2]
        lot_k += 1
        lot = generate_lot(random_lot_params(rng), rng)
        appearance = resolve_appearance(AppearanceConfig(preset=app_name), lot, rng)
        model = world_spec(lot, appearance, cfg).compile()
        data = mujoco.MjData(model)
        root_j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "spr/root")
        qa = int(model.jnt_qposadr[root_j])
        plates = np.array(
            [g for g in range(model.ngeom) if "/plate/" in (model.geom(g).name or "")], dtype=np.int64
        )
        sensors = [CameraSensor(model, c, rng, shadows=appearance.shadows) for c in cam_cfgs]
        mapper = LabelMapper(model)
        try:
            n = min(spec.frames_per_lot, spec.frames - len(frames))
            views = [
                (p, cam) for p in _poses(lot, math.ceil(n / len(sensors)), rng, **pose_kw) for cam in sensors
            ]
            for (x, y, yaw), cam in views[:n]:
                data.qpos[qa : qa + 3] = (x, y, data.qpos[qa + 2])
                data.qpos[qa + 3 : qa + 7] = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
                mujoco.mj_forward(model, data)
                rgb = cam.sample(model, data, 0.0).image
                seg = cam.render_segmentation(data)
                lab = mapper.label(seg, 0.0, cam.name, cam.intrinsics, cam.mount).to_seg_classes()
                gt_plates = plate_boxes(seg, plates)
                found = anonymizer.detect(rgb, lab)
                s = evaluate_boxes(found, gt_plates, rgb.shape[:2])
                plate_tp, plate_fp, plate_fn = plate_tp + s.tp, plate_fp + s.fp, plate_fn + s.fn
                if gt_plates:
                    covered.append(s.covered)
                rgb, _ = anonymizer(rgb, lab, known=gt_plates)
                if spec.size is not None:
                    rgb = cv2.resize(rgb, tuple(spec.size), interpolation=cv2.INTER_AREA)
                    lab = downsample_labels(lab, spec.size)
                k = len(frames)
                name = f"{k:05d}.png"
                cv2.imwrite(str(out / "images" / name), rgb[:, :, ::-1])
                cv2.imwrite(str(out / "labels" / name), lab)
                frames.append(
                    {
                        "image": f"images/{name}",
                        "label": f"labels/{name}",
                        "appearance": app_name,
                        "camera": cam.name,
                        "lot_seed": lot_seed,
                        "layout": lot.params.layout,
                        "pose": [round(x, 4), round(y, 4), round(yaw, 5)],
                        "plates": [list(b) for b in gt_plates],
                        "plates_detected": [list(b) for b in found],
                    }
                )
                if progress is not None:
                    progress(len(frames), spec.frames)
            _write_meta(
                out, spec, cam_cfgs, frames, lot_k, (plate_tp, plate_fp, plate_fn), covered, complete=False
            )
        finally:
            for cam in sensors:
                cam.close()
    return _write_meta(
        out, spec, cam_cfgs, frames, lot_k, (plate_tp, plate_fp, plate_fn), covered, complete=True
    )


def _write_meta(
    out: Path, spec: DatasetSpec, cam_cfgs, frames, lots, plate_counts, covered, complete: bool
) -> dict:
    """meta.json, rewritten atomically after every lot (``complete`` false until the last frame), so an
    interrupted run leaves a usable dataset of the frames written so far."""
    cam_cfg = cam_cfgs[0]
    counts = np.zeros(len(SegClass), dtype=np.int64)
    if complete:
        for f in frames:
            lab = cv2.imread(str(out / f["label"]), cv2.IMREAD_UNCHANGED)
            counts += np.bincount(lab.ravel(), minlength=len(SegClass))
    tp, fp, fn = plate_counts
    meta = {
        "complete": complete,
        "frames": frames,
        "spec": {
            "frames": spec.frames,
            "appearance": spec.appearance,
            "size": spec.size,
            "seed": spec.seed,
            "frames_per_lot": spec.frames_per_lot,
            "cameras": spec.cameras,
        },
        "camera": {
            "name": cam_cfg.name,
            "width": cam_cfg.width,
            "height": cam_cfg.height,
            "hfov_deg": cam_cfg.hfov_deg,
        },
        "cameras": [c.name for c in cam_cfgs],
        "lots": lots,
        "class_share": {c.name: float(counts[c] / max(1, counts.sum())) for c in SegClass}
        if complete
        else None,
        "plate_detector": {
            "tp": tp,
            "fp": fp,
            "fn": fn,
            "recall": tp / (tp + fn) if tp + fn else None,
            "precision": tp / (tp + fp) if tp + fp else None,
            "mean_covered": float(np.mean(covered)) if covered else None,
        },
    }
    tmp = out / "meta.json.tmp"
    tmp.write_text(json.dumps(meta, indent=1))
    tmp.replace(out / "meta.json")
    return meta


def load_dataset(folder: Path) -> tuple[np.ndarray, np.ndarray, dict]:
    """(images N×H×W×3 uint8, labels N×H×W uint8 SegClass, meta) of an ``spr dataset`` folder."""
    import cv2

    folder = Path(folder)
    meta_path = folder / "meta.json"
    if not meta_path.is_file():
        raise FileNotFoundError(f"{folder}: no meta.json (not an `spr dataset` folder)")
    meta = json.loads(meta_path.read_text())
    frames = meta["frames"]
    if not frames:
        raise ValueError(f"{folder}: the dataset has no frames")
    imgs, labs = [], []
    for f in frames:
        bgr = cv2.imread(str(folder / f["image"]), cv2.IMREAD_COLOR)
        lab = cv2.imread(str(folder / f["label"]), cv2.IMREAD_UNCHANGED)
        if bgr is None or lab is None:
            raise ValueError(f"{folder}: cannot read {f['image']} or {f['label']}")
        imgs.append(bgr[:, :, ::-1])
        labs.append(lab)
    return np.stack(imgs), np.stack(labs), meta
