"""Segmentation training data rendered by the twin: RGB + label pairs from randomised lots and poses.

:func:`generate` draws a lot (:func:`random_lot_params` → ``sim.world.lot.generate_lot``), its appearance
(``default`` / ``hard`` preset, alternating per lot with ``mixed``, or the domain-randomisation preset
``random`` of ``sim.world.appearance``), builds the MuJoCo world with the robot
(``sim.world.mjcf.world_spec``), then places the robot at random poses near the patrol route (heading
along the route or turned towards the stalls, with position and heading noise, clear of vehicles) and
renders the robot's camera (``sim.sensors.camera.CameraSensor``: RGB with sensor noise, and the
ground-truth label image converted to :class:`perception.types.SegClass`).

``cameras="random"`` draws each frame's view from :data:`VIEW_MIX` instead, so one model learns side
cameras and bird's-eye images alike:

* ``patrol``: the scenario robot's side cameras, as ``cameras="patrol"``;
* ``perspective``: a camera of its own per lot (HFOV 55–110°, lens distortion from the appearance's
  imaging ranges) at any height 0.5–2.2 m, pitch 12–65° and heading;
* ``top``: a near top-down camera (pitch 75–90°, HFOV 50–90°) 2.5–9 m above the ground (indoors: under
  the ceiling), in a third of the frames with a black box in the middle where an around-view system
  draws its own vehicle;
* ``avm``: an around-view (AVM) composite: four wide cameras (HFOV 150°) on a virtual car 4.2–5.0 m
  long, 0.6–1.1 m high, warped onto the ground by the perception library's IPM
  (``perception.camera.BevWarper``) and stitched by sector around the car, which is drawn black, as
  AVM images are; what stands above the ground smears outwards, as it does in a real AVM image.

The robot is moved off the paved area for the views that are not its own. Pixels no camera sees and the
black car box are labelled :data:`IGNORE`. Every frame of a world whose appearance has imaging effects
goes through ``sim.world.appearance.apply_imaging`` (exposure, white balance, noise, blur, vignetting,
JPEG) after the plates are blurred.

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

APPEARANCES = ("default", "hard", "mixed", "random")
CAMERA_SETS = ("front", "patrol", "all", "random")  # robot's cameras | side pair | both | VIEW_MIX
VIEW_MIX: dict[str, float] = {"patrol": 0.25, "perspective": 0.25, "top": 0.2, "avm": 0.3}
"""share of each view kind in a ``cameras="random"`` dataset"""
VIEW_CAMERA = "dataset/view"
"""the world camera that the views other than the robot's own are rendered from"""
IGNORE = 255
"""label of pixels that no camera sees (an AVM's corners, its car box): left out of training"""
AVM_SIZES = ((480, 480), (640, 320), (512, 384), (384, 512), (320, 640))
"""(W, H) [px] of AVM composites (rows = the car's forward direction before a random quarter turn)"""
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


def random_lot_params(rng: np.random.Generator, wide: bool = False):
    """A varied, feasible ``sim.world.lot.LotConfig``: layout, rows, stall size, line width/colour, double
    lines, occupancy, structure. ``wide``: paint 0.08–0.22 m wide, yellow a third of the time, more
    double lines (the ranges of ``random`` datasets; False gives what the held-out sets were drawn from)."""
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
            line_width=float(rng.uniform(0.08, 0.22) if wide else rng.uniform(0.10, 0.15)),
            line_color=str(rng.choice(["white", "yellow"], p=[0.67, 0.33] if wide else [0.75, 0.25])),
            double_lines=bool(rng.random() < (0.3 if wide else 0.2)),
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
    values = np.array([*range(len(SegClass)), IGNORE], dtype=lab.dtype)
    onehot = (lab[..., None] == values).astype(np.float32)
    onehot[..., SegClass.MARKING] *= 1.001
    small = cv2.resize(onehot, tuple(size), interpolation=cv2.INTER_AREA)
    return values[np.argmax(small, axis=2)].astype(np.uint8)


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


def _capture(
    cam, model, data, mapper, plates, anonymizer, stats: dict
) -> tuple[np.ndarray, np.ndarray, list]:
    """Render ``cam`` now: (RGB with the plates blurred, SegClass labels, the plates' boxes); the plate
    detector's score against the known boxes is added to ``stats``."""
    from perception.anonymize import evaluate_boxes

    rgb = cam.sample(model, data, 0.0).image
    seg = cam.render_segmentation(data)
    lab = mapper.label(seg, 0.0, cam.name, cam.intrinsics, cam.mount).to_seg_classes()
    gt_plates = plate_boxes(seg, plates)
    found = anonymizer.detect(rgb, lab)
    sc = evaluate_boxes(found, gt_plates, rgb.shape[:2])
    stats["tp"] += sc.tp
    stats["fp"] += sc.fp
    stats["fn"] += sc.fn
    if gt_plates:
        stats["covered"].append(sc.covered)
    stats["found"] = found
    rgb, _ = anonymizer(rgb, lab, known=gt_plates)
    return rgb, lab, gt_plates


def _set_robot(model, data, qa: int, x: float, y: float, yaw: float) -> None:
    data.qpos[qa : qa + 3] = (x, y, data.qpos[qa + 2])
    data.qpos[qa + 3 : qa + 7] = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def place_view(model, cam_id: int, x: float, y: float, yaw: float, mount) -> None:
    """Put the world camera ``cam_id`` where a camera at ``mount`` (``perception.geometry.Mount`` in a
    body frame) is when that body stands at (x, y, yaw) [m, rad] on the ground; ``mujoco.mj_camlight``
    (or ``mj_forward``) then updates it."""
    from perception.geometry import Mount
    from sim.sensors.camera import mount_to_mujoco_camera

    c, s = math.cos(yaw), math.sin(yaw)
    world = Mount(
        x + c * mount.x - s * mount.y,
        y + s * mount.x + c * mount.y,
        mount.z,
        mount.roll,
        mount.pitch,
        yaw + mount.yaw,
    )
    pos, quat = mount_to_mujoco_camera(world)
    model.cam_pos[cam_id] = pos
    model.cam_quat[cam_id] = quat


@dataclass(frozen=True)
class AvmRig:
    """A virtual car's four AVM cameras: car length, width [m]; camera mounts in the car frame (x forward,
    origin at the car's centre on the ground); the BEV the composite covers."""

    length: float
    width: float
    mounts: tuple
    bev: object
    turn: bool
    """rotate the composite a quarter turn (the car lies across the image)"""


def avm_rig(rng: np.random.Generator) -> AvmRig:
    """A random AVM rig: car 4.2–5.0 × 1.75–2.0 m; front/rear cameras 0.6–1.1 m high pitched 35–60°,
    mirror cameras 0.9–1.1 m high pitched 60–85°; 1.5–3.5 cm a pixel, composite size from ``AVM_SIZES``."""
    from perception.camera import BevSpec
    from perception.geometry import Mount

    length, width = float(rng.uniform(4.2, 5.0)), float(rng.uniform(1.75, 2.0))
    r = math.radians
    side_x, side_h = float(rng.uniform(-0.2, 0.4)), float(rng.uniform(0.9, 1.1))
    mounts = (
        Mount(length / 2 - 0.1, 0.0, float(rng.uniform(0.6, 1.0)), 0.0, r(rng.uniform(35, 60)), 0.0),
        Mount(-length / 2 + 0.1, 0.0, float(rng.uniform(0.8, 1.1)), 0.0, r(rng.uniform(35, 60)), math.pi),
        Mount(side_x, width / 2, side_h, 0.0, r(rng.uniform(60, 85)), math.pi / 2),
        Mount(side_x, -width / 2, side_h, 0.0, r(rng.uniform(60, 85)), -math.pi / 2),
    )
    w_px, h_px = AVM_SIZES[int(rng.integers(0, len(AVM_SIZES)))]
    mpp = max(float(rng.uniform(0.015, 0.035)), (length + 2.0) / h_px, (width + 2.0) / w_px)
    x, y = h_px * mpp / 2, w_px * mpp / 2
    return AvmRig(length, width, mounts, BevSpec(-x, x, -y, y, mpp), bool(rng.random() < 0.5))


class AvmCompositor:
    """Warps the rig's four camera images onto the ground (``perception.camera.BevWarper``) and stitches
    them: each ground pixel from the camera of its sector (front, rear, left, right, split along the car's
    diagonals), or any camera that sees it; the car box and unseen pixels black and :data:`IGNORE`."""

    def __init__(self, rig: AvmRig, intrinsics):
        from perception.camera import BevWarper

        self.rig = rig
        self.warpers = [BevWarper(intrinsics, m, rig.bev, "remap") for m in rig.mounts]
        rows, cols = rig.bev.shape
        rr, cc = np.mgrid[0:rows, 0:cols]
        xy = rig.bev.bev_to_base(np.column_stack((rr.ravel(), cc.ravel()))).reshape(rows, cols, 2)
        ang = np.arctan2(xy[..., 1], xy[..., 0])
        corner = math.atan2(rig.width / 2, rig.length / 2)
        sector = np.where(
            np.abs(ang) <= corner, 0, np.where(np.abs(ang) >= math.pi - corner, 1, np.where(ang > 0, 2, 3))
        )
        valid = np.stack([w.valid for w in self.warpers])
        choice = np.where(np.take_along_axis(valid, sector[None], 0)[0], sector, -1)
        for k in range(4):
            choice = np.where((choice < 0) & valid[k], k, choice)
        car = (np.abs(xy[..., 0]) <= rig.length / 2 + 0.15) & (np.abs(xy[..., 1]) <= rig.width / 2 + 0.15)
        choice[car] = -1
        self.choice = choice

    def compose(self, images, labels, gains) -> tuple[np.ndarray, np.ndarray]:
        """(RGB, labels) of the composite from the four cameras' images and labels (rig order)."""
        import cv2

        rows, cols = self.rig.bev.shape
        rgb = np.zeros((rows, cols, 3), np.uint8)
        lab = np.full((rows, cols), IGNORE, np.uint8)
        for k, (w, img, lb, g) in enumerate(zip(self.warpers, images, labels, gains)):
            sel = self.choice == k
            if not sel.any():
                continue
            warped = w.warp(img, cv2.INTER_LINEAR).astype(np.float32) * np.float32(g)
            rgb[sel] = np.clip(warped[sel], 0, 255).astype(np.uint8)
            lab[sel] = w.warp(lb, cv2.INTER_NEAREST, border=IGNORE)[sel]
        if self.rig.turn:
            rgb, lab = np.ascontiguousarray(np.rot90(rgb)), np.ascontiguousarray(np.rot90(lab))
        return rgb, lab


def _random_shots(model, data, qa, lot, appearance, n, rng, capture, home):
    """Frames of one world for ``cameras="random"``: yields (RGB, labels, view kind, camera, pose)."""
    import mujoco

    from perception.geometry import Mount
    from robot.config import PATROL_CAMERAS, CameraConfig
    from sim.sensors.camera import CameraSensor
    from sim.world.appearance import WIDEST_VIEW_DEG, lamp_positions

    im = appearance.imaging
    r = math.radians
    k1 = float(rng.uniform(*im.distortion_k1)) if im.distortion_k1[0] < im.distortion_k1[1] else 0.0
    cfgs = {
        "perspective": CameraConfig(
            name="perspective",
            hfov_deg=float(rng.uniform(55, WIDEST_VIEW_DEG)),
            distortion=(k1, -k1 / 4, 0.0, 0.0, 0.0),
        ),
        "top": CameraConfig(name="top", hfov_deg=float(rng.uniform(50, 90))),
        "avm": CameraConfig(name="avm", hfov_deg=150.0),
    }
    sh = appearance.shadows
    patrol = [CameraSensor(model, c, rng, shadows=sh) for c in PATROL_CAMERAS]
    views = {k: CameraSensor(model, c, rng, shadows=sh, camera_name=VIEW_CAMERA) for k, c in cfgs.items()}
    cam_id = views["top"].cam_id
    lamps = [model.light(f"static/lamp/{k}").id for k in range(len(appearance.lamps))]
    rig = avm_rig(rng)
    compositor = None
    clear = clearance_check(lot, margin=0.3)
    kinds, weights = list(VIEW_MIX), np.array(list(VIEW_MIX.values()))
    try:
        for x, y, yaw in _poses(lot, n, rng, turn_prob=0.1, random_prob=0.2):
            kind = kinds[int(rng.choice(len(kinds), p=weights / weights.sum()))]
            if kind == "avm":
                c, s = math.cos(yaw), math.sin(yaw)
                pts = [(a * rig.length / 2, b * rig.width / 2) for a in (-1, 0, 1) for b in (-1, 0, 1)]
                if not all(clear((x + c * a - s * b, y + s * a + c * b)) for a, b in pts):
                    kind = "top"
            if lamps:
                centre = np.array([x, y]) + rng.normal(0.0, 3.0, 2)
                for lid, pos in zip(lamps, lamp_positions(appearance, centre)):
                    model.light_pos[lid] = pos
            _set_robot(model, data, qa, *((x, y, yaw) if kind == "patrol" else home))
            mujoco.mj_forward(model, data)
            if kind == "patrol":
                cam = patrol[int(rng.integers(0, len(patrol)))]
                rgb, lab, _ = capture(cam)
                yield rgb, lab, kind, cam.name, (x, y, yaw)
            elif kind == "perspective":
                mount = Mount(
                    0.0,
                    0.0,
                    float(rng.uniform(0.5, 2.2)),
                    0.0,
                    r(rng.uniform(12, 65)),
                    r(rng.uniform(-180, 180)),
                )
                place_view(model, cam_id, x, y, yaw, mount)
                mujoco.mj_camlight(model, data)
                rgb, lab, _ = capture(views[kind])
                yield rgb, lab, kind, kind, (x, y, yaw)
            elif kind == "top":
                top = appearance.ceiling - 0.4 if appearance.ceiling is not None else 9.0
                height = (
                    float(rng.uniform(min(2.0, top), top))
                    if appearance.ceiling is not None
                    else float(rng.uniform(2.5, 9.0))
                )
                off = rng.uniform(-4.0, 4.0, 2)  # over the aisle or the stalls beside it
                mount = Mount(*off, height, 0.0, r(rng.uniform(75, 89.5)), r(rng.uniform(-180, 180)))
                place_view(model, cam_id, x, y, yaw, mount)
                mujoco.mj_camlight(model, data)
                cam = views[kind]
                rgb, lab, _ = capture(cam)
                if rng.random() < 1 / 3:  # the black box of an AVM's own car
                    f = cam.intrinsics.fx / height
                    hl, hw = rng.uniform(4.2, 5.0) * f / 2, rng.uniform(1.75, 2.0) * f / 2
                    if rng.random() < 0.5:
                        hl, hw = hw, hl
                    h, w = lab.shape
                    hl, hw = min(hl, 0.3 * h), min(hw, 0.3 * w)
                    sl = np.s_[
                        max(0, int(h / 2 - hl)) : int(h / 2 + hl), max(0, int(w / 2 - hw)) : int(w / 2 + hw)
                    ]
                    rgb[sl] = 0
                    lab[sl] = IGNORE
                yield rgb, lab, kind, kind, (x, y, yaw)
            else:
                cam = views["avm"]
                if compositor is None:
                    compositor = AvmCompositor(rig, cam.intrinsics)
                imgs, labs = [], []
                for m in rig.mounts:
                    place_view(model, cam_id, x, y, yaw, m)
                    mujoco.mj_camlight(model, data)
                    rgb, lab, _ = capture(cam)
                    imgs.append(rgb)
                    labs.append(lab)
                rgb, lab = compositor.compose(imgs, labs, rng.uniform(0.88, 1.12, 4))
                yield rgb, lab, kind, kind, (x, y, yaw)
    finally:
        for cam in (*patrol, *views.values()):
            cam.close()


def generate(
    spec: DatasetSpec,
    out: Path,
    progress: Callable[[int, int], None] | None = None,
    robot_cfg=None,
) -> dict:
    """Render ``spec.frames`` pairs into ``out`` (created; must not hold a dataset already); returns
    the meta dict also written as ``meta.json``."""
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")  # headless CPU rendering
    import mujoco

    from perception.anonymize import Anonymizer
    from robot.config import RobotConfig
    from sim.sensors.labels import LabelMapper
    from sim.world.appearance import AppearanceConfig, apply_imaging, draw_imaging, resolve_appearance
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
    stats = {"tp": 0, "fp": 0, "fn": 0, "covered": []}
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
        lot = generate_lot(random_lot_params(rng, wide=spec.appearance == "random"), rng)
        appearance = resolve_appearance(AppearanceConfig(preset=app_name), lot, rng)
        world = world_spec(lot, appearance, cfg)
        if spec.cameras == "random":
            world.worldbody.add_camera(name=VIEW_CAMERA, pos=[0.0, 0.0, 10.0])
        model = world.compile()
        data = mujoco.MjData(model)
        root_j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "spr/root")
        qa = int(model.jnt_qposadr[root_j])
        plates = np.array(
            [g for g in range(model.ngeom) if "/plate/" in (model.geom(g).name or "")], dtype=np.int64
        )
        mapper = LabelMapper(model)

        def capture(cam, model=model, data=data, mapper=mapper, plates=plates):
            return _capture(cam, model, data, mapper, plates, anonymizer, stats)

        n = min(spec.frames_per_lot, spec.frames - len(frames))
        if spec.cameras == "random":
            gx0, gy0 = appearance.texture_bounds[:2]
            shots = _random_shots(
                model, data, qa, lot, appearance, n, rng, capture, (gx0 + 3.0, gy0 + 3.0, 0.0)
            )
        else:
            shots = _robot_shots(model, data, qa, lot, appearance, cam_cfgs, n, rng, capture, pose_kw)
        for rgb, lab, kind, cam_name, (x, y, yaw) in shots:
            if appearance.imaging != type(appearance.imaging)():
                rgb = apply_imaging(rgb, draw_imaging(appearance.imaging, rng), rng)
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
                    "view": kind,
                    "camera": cam_name,
                    "lot_seed": lot_seed,
                    "layout": lot.params.layout,
                    "ground": appearance.ground,
                    "lighting": appearance.lighting,
                    "pose": [round(x, 4), round(y, 4), round(yaw, 5)],
                    "plates_detected": [list(b) for b in stats.pop("found", [])],
                }
            )
            if progress is not None:
                progress(len(frames), spec.frames)
            if len(frames) >= spec.frames:
                break
        shots.close()
        _write_meta(out, spec, cam_cfgs, frames, lot_k, stats, complete=False)
    return _write_meta(out, spec, cam_cfgs, frames, lot_k, stats, complete=True)


def _robot_shots(model, data, qa, lot, appearance, cam_cfgs, n, rng, capture, pose_kw):
    """Frames of one world from the robot's own cameras: yields (RGB, labels, view, camera, pose)."""
    import mujoco

    from sim.sensors.camera import CameraSensor

    sensors = [CameraSensor(model, c, rng, shadows=appearance.shadows) for c in cam_cfgs]
    try:
        views = [
            (p, cam) for p in _poses(lot, math.ceil(n / len(sensors)), rng, **pose_kw) for cam in sensors
        ]
        for (x, y, yaw), cam in views[:n]:
            _set_robot(model, data, qa, x, y, yaw)
            mujoco.mj_forward(model, data)
            rgb, lab, _ = capture(cam)
            yield rgb, lab, "robot", cam.name, (x, y, yaw)
    finally:
        for cam in sensors:
            cam.close()


def _write_meta(out: Path, spec: DatasetSpec, cam_cfgs, frames, lots, stats: dict, complete: bool) -> dict:
    """meta.json, rewritten atomically after every lot (``complete`` false until the last frame), so an
    interrupted run leaves a usable dataset of the frames written so far."""
    cam_cfg = cam_cfgs[0]
    counts = np.zeros(len(SegClass), dtype=np.int64)
    if complete:
        for f in frames:
            lab = cv2.imread(str(out / f["label"]), cv2.IMREAD_UNCHANGED)
            counts += np.bincount(lab.ravel(), minlength=256)[: len(SegClass)]
    tp, fp, fn, covered = stats["tp"], stats["fp"], stats["fn"], stats["covered"]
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
