"""Ground-truth label images (class and instance per pixel) from MuJoCo segmentation renders.

Classes follow the world's body and geom names (``sim.world.mjcf``): ``static/ground/*`` -> GROUND,
``marking/*`` -> MARKING, ``vehicle/*`` (the body or any geom beneath it) -> VEHICLE, other ``static/*`` ->
STATIC, everything else (the robot ``spr/*``, sky, unnamed things) -> OTHER. A geom without a matching name
takes the class of its nearest named ancestor body.

Instances: one id per labelled object, 1-based, stable for a compiled model: ``marking/<id>``,
``vehicle/<id>``, ``static/<kind>/<id>`` (ground included); 0 = no instance (OTHER).
Label images reach the scoring/ground-truth accessor only, never a :class:`robot.hal.SensorFrame`.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import mujoco
import numpy as np

from perception.geometry import CameraIntrinsics, Mount
from perception.types import SegClass


class LabelClass(IntEnum):
    """Ground-truth classes of the label images."""

    GROUND = 0
    MARKING = 1
    VEHICLE = 2
    STATIC = 3
    OTHER = 4


# LabelClass -> perception.types.SegClass (STATIC and OTHER both become OTHER).
_TO_SEG = np.array(
    [SegClass.GROUND, SegClass.MARKING, SegClass.VEHICLE, SegClass.OTHER, SegClass.OTHER], dtype=np.uint8
)


@dataclass(frozen=True, eq=False)
class LabelImage:
    """Per-pixel ground truth of one camera exposure.

    classes: H×W uint8 :class:`LabelClass`. instances: H×W int32 instance id (0 = none).
    instance_names: id -> object name (e.g. ``"vehicle/12"``). intrinsics/extrinsics as in the
    matching :class:`robot.hal.CameraImage`.
    """

    stamp: float
    camera: str
    classes: np.ndarray
    instances: np.ndarray
    instance_names: dict[int, str]
    intrinsics: CameraIntrinsics
    extrinsics: Mount

    def to_seg_classes(self) -> np.ndarray:
        """H×W uint8 of :class:`perception.types.SegClass` values (STATIC/OTHER -> OTHER)."""
        return _TO_SEG[self.classes]

    def mask(self, name: str) -> np.ndarray:
        """Boolean H×W mask of the instance called ``name`` (all False if not visible)."""
        ids = [i for i, n in self.instance_names.items() if n == name]
        return np.isin(self.instances, ids) if ids else np.zeros(self.instances.shape, dtype=bool)


def _object_key(name: str) -> tuple[LabelClass, str] | None:
    """(class, instance name) for a world element name, or None if the name carries no label."""
    parts = name.split("/")
    if parts[0] == "marking" and len(parts) >= 2:
        return LabelClass.MARKING, "/".join(parts[:2])
    if parts[0] == "vehicle" and len(parts) >= 2:
        return LabelClass.VEHICLE, "/".join(parts[:2])
    if parts[0] == "static" and len(parts) >= 3:
        cls = LabelClass.GROUND if parts[1] == "ground" else LabelClass.STATIC
        return cls, "/".join(parts[:3])
    if parts[0] == "spr":
        return LabelClass.OTHER, ""
    return None


class LabelMapper:
    """Look-up tables geom id -> (class, instance) for one compiled model."""

    def __init__(self, model: mujoco.MjModel):
        self.model = model
        ng = model.ngeom
        self.geom_class = np.full(ng + 1, LabelClass.OTHER, dtype=np.uint8)  # last entry: background
        self.geom_instance = np.zeros(ng + 1, dtype=np.int32)
        self.instance_names: dict[int, str] = {}
        ids: dict[str, int] = {}
        for g in range(ng):
            key = _object_key(model.geom(g).name)
            b = int(model.geom_bodyid[g])
            while key is None and b > 0:
                key = _object_key(model.body(b).name)
                b = int(model.body_parentid[b])
            if key is None or not key[1]:
                continue
            cls, inst = key
            if inst not in ids:
                ids[inst] = len(ids) + 1
                self.instance_names[ids[inst]] = inst
            self.geom_class[g] = cls
            self.geom_instance[g] = ids[inst]

    def label(
        self, seg: np.ndarray, stamp: float, camera: str, intrinsics: CameraIntrinsics, extrinsics: Mount
    ) -> LabelImage:
        """Turn a segmentation render (H×W×2: object id, object type) into a :class:`LabelImage`."""
        objid, objtype = seg[..., 0], seg[..., 1]
        is_geom = (objtype == int(mujoco.mjtObj.mjOBJ_GEOM)) & (objid >= 0) & (objid < self.model.ngeom)
        idx = np.where(is_geom, objid, self.model.ngeom)
        return LabelImage(
            stamp=stamp,
            camera=camera,
            classes=self.geom_class[idx],
            instances=self.geom_instance[idx],
            instance_names=dict(self.instance_names),
            intrinsics=intrinsics,
            extrinsics=extrinsics,
        )
