"""Ground-truth label images: name -> class/instance mapping, pixels, SegClass conversion."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import pytest

from perception.types import SegClass
from robot.config import CameraConfig, MountConfig, RobotConfig, SensorsConfig
from sim.bench.sensors import sensor_rig_xml
from sim.sensors.camera import CameraSensor
from sim.sensors.labels import LabelClass, LabelMapper

CAM = CameraConfig(
    name="front", width=320, height=240, noise_std=0.0, mount=MountConfig(x=0.95, z=1.0, pitch_deg=10.0)
)
CFG = RobotConfig(sensors=SensorsConfig(cameras=(CAM,)))
# A mast in front of the camera (robot: OTHER), a marking, two cars (one with an unnamed geom on a child
# body), a pole and a curb; sky above the horizon.
XML = f"""<mujoco><visual><global offwidth="640" offheight="480"/></visual><worldbody>
<light directional="true" pos="0 0 10" dir="0 0 -1"/>
<geom name="static/ground/0" type="plane" size="60 60 0.1" rgba="0.3 0.3 0.3 1"/>
<geom name="marking/7" type="box" pos="4 0 0.002" size="1.5 0.08 0.002" rgba="1 1 1 1"/>
<geom name="marking/8/a" type="box" pos="4 1.5 0.002" size="1.5 0.08 0.002" rgba="1 1 1 1"/>
<body name="vehicle/3" pos="9 -2.5 0"><geom name="vehicle/3/body" type="box" pos="0 0 0.7" size="2 0.9 0.5"/>
  <body name="vehicle/3/wheels"><geom type="cylinder" pos="1.3 0.9 0.32" size="0.32 0.1" euler="90 0 0"/></body></body>
<body name="vehicle/4" pos="9 2.5 0"><geom type="box" pos="0 0 0.7" size="2 0.9 0.5"/></body>
<geom name="static/pole/0" type="cylinder" pos="14 0 3" size="0.2 3"/>
<geom name="static/curb/0" type="box" pos="20 0 0.1" size="0.3 10 0.1"/>
<geom name="unlabelled" type="sphere" pos="30 0 30" size="1"/>
{sensor_rig_xml(CFG, extra_xml='<geom name="spr/mast" type="box" pos="1.6 -0.3 1.0" size="0.03 0.03 0.3"/>')}
</worldbody></mujoco>"""


@pytest.fixture(scope="module")
def scene():
    model = mujoco.MjModel.from_xml_string(XML)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    cam = CameraSensor(model, CAM, np.random.default_rng(0))
    yield model, data, cam
    cam.close()


def _gid(model, name):
    return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)


def test_mapper_classes_and_instances(scene):
    model, _, _ = scene
    m = LabelMapper(model)
    cls = {model.geom(g).name or f"#{g}": int(m.geom_class[g]) for g in range(model.ngeom)}
    assert cls["static/ground/0"] == LabelClass.GROUND
    assert cls["marking/7"] == cls["marking/8/a"] == LabelClass.MARKING
    assert cls["vehicle/3/body"] == LabelClass.VEHICLE
    assert cls["static/pole/0"] == cls["static/curb/0"] == LabelClass.STATIC
    assert cls["spr/mast"] == cls["spr/body"] == cls["unlabelled"] == LabelClass.OTHER
    names = {v: k for k, v in m.instance_names.items()}
    assert set(names) == {
        "static/ground/0",
        "marking/7",
        "marking/8",
        "vehicle/3",
        "vehicle/4",
        "static/pole/0",
        "static/curb/0",
    }
    # Unnamed geoms take their ancestors' labels: vehicle/3's wheel (child body) and vehicle/4's box.
    wheel = int(model.body("vehicle/3/wheels").geomadr[0])
    box4 = int(model.body("vehicle/4").geomadr[0])
    assert m.geom_instance[wheel] == m.geom_instance[_gid(model, "vehicle/3/body")] == names["vehicle/3"]
    assert m.geom_class[box4] == LabelClass.VEHICLE and m.geom_instance[box4] == names["vehicle/4"]
    assert m.geom_instance[_gid(model, "spr/mast")] == 0 and m.geom_instance[_gid(model, "unlabelled")] == 0
    assert m.geom_instance[_gid(model, "marking/7")] != m.geom_instance[_gid(model, "marking/8/a")]


def test_label_image_pixels(scene):
    model, data, cam = scene
    lab = cam.label_image(model, data, stamp=2.0)
    assert (
        lab.stamp == 2.0
        and lab.camera == "front"
        and lab.classes.shape == (240, 320)
        and lab.classes.dtype == np.uint8
    )
    assert lab.intrinsics == CAM.intrinsics() and lab.extrinsics == CAM.mount.to_mount()
    seg = cam.render_segmentation(data)
    # Every pixel agrees with the raw segmentation through the names.
    for name, cls in (
        ("marking/7", LabelClass.MARKING),
        ("vehicle/3/body", LabelClass.VEHICLE),
        ("static/pole/0", LabelClass.STATIC),
    ):
        px = (seg[..., 1] == mujoco.mjtObj.mjOBJ_GEOM) & (seg[..., 0] == _gid(model, name))
        assert px.sum() > 20, name
        assert (lab.classes[px] == cls).all()
    assert (lab.classes[0] == LabelClass.OTHER).all()  # sky row
    assert (lab.classes[-1] == LabelClass.GROUND).all()  # ground just in front
    mast = (seg[..., 0] == _gid(model, "spr/mast")) & (seg[..., 1] == mujoco.mjtObj.mjOBJ_GEOM)
    assert (
        mast.sum() > 20 and (lab.classes[mast] == LabelClass.OTHER).all() and (lab.instances[mast] == 0).all()
    )
    geoms3 = [_gid(model, "vehicle/3/body"), int(model.body("vehicle/3/wheels").geomadr[0])]
    assert np.array_equal(
        lab.mask("vehicle/3"), np.isin(seg[..., 0], geoms3) & (seg[..., 1] == mujoco.mjtObj.mjOBJ_GEOM)
    )
    assert lab.mask("vehicle/3").any() and lab.mask("vehicle/4").any() and not lab.mask("vehicle/99").any()
    assert set(np.unique(lab.classes)) == set(LabelClass)


def test_to_seg_classes(scene):
    model, data, cam = scene
    lab = cam.label_image(model, data)
    seg = lab.to_seg_classes()
    for lc, sc in (
        (LabelClass.GROUND, SegClass.GROUND),
        (LabelClass.MARKING, SegClass.MARKING),
        (LabelClass.VEHICLE, SegClass.VEHICLE),
        (LabelClass.STATIC, SegClass.OTHER),
        (LabelClass.OTHER, SegClass.OTHER),
    ):
        sel = lab.classes == lc
        assert sel.any() and (seg[sel] == sc).all()


def test_labels_not_in_camera_image(scene):
    model, data, cam = scene
    img = cam.sample(model, data, 0.0)
    assert not any("label" in f or "instance" in f for f in vars(img))
