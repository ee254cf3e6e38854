import math
import os
import warnings
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import pytest

from perception.geometry import R_BODY_FROM_OPTICAL
from robot.config import CameraConfig, ConfigError, MountConfig, RobotConfig, SensorsConfig, validate
from sim.world.robot_model import (
    ROBOT_XML_PATH,
    SCENE_XML_PATH,
    WHEEL_MASS,
    ackermann_angles,
    ackermann_polycoef,
    flat_scene_spec,
    robot_spec,
    robot_xml,
    scene_xml,
)

ROOT = Path(__file__).resolve().parents[3]
SCENES = sorted((ROOT / "assets").rglob("scene*.xml"))


def test_shipped_assets_equal_the_generator_output():
    assert ROBOT_XML_PATH.read_text() == robot_xml(RobotConfig())
    assert SCENE_XML_PATH.read_text() == scene_xml()


@pytest.mark.parametrize("path", SCENES, ids=[str(p.relative_to(ROOT)) for p in SCENES])
def test_every_shipped_scene_compiles_and_steps_2s_without_warnings(path):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a compiler warning fails the test
        model = mujoco.MjModel.from_xml_path(str(path))
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    lo, hi = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
    for _ in range(int(2.0 / model.opt.timestep) // 25):
        data.ctrl[:] = rng.uniform(lo, hi)
        mujoco.mj_step(model, data, nstep=25)
    assert all(w.number == 0 for w in data.warning), [w.number for w in data.warning]
    assert np.all(np.isfinite(data.qpos))
    assert abs(data.qpos[2]) < 0.01  # still on its wheels


def test_spr_names_and_sensor_frames():
    cfg = RobotConfig()
    model = robot_spec(cfg).compile()
    names = [model.body(i).name for i in range(1, model.nbody)]
    names += [model.joint(i).name for i in range(model.njnt)] + [
        model.geom(i).name for i in range(model.ngeom)
    ]
    names += [model.site(i).name for i in range(model.nsite)] + [
        model.actuator(i).name for i in range(model.nu)
    ]
    assert names and all(n.startswith("spr/") for n in names)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    for name, mc in [
        ("imu", cfg.sensors.imu.mount),
        ("lidar", cfg.sensors.lidar.mount),
        ("lrf", cfg.sensors.lrf.mount),
    ]:
        m = mc.to_mount()
        sid = model.site(f"spr/{name}").id
        np.testing.assert_allclose(data.site_xpos[sid], m.translation, atol=1e-9)
        np.testing.assert_allclose(data.site_xmat[sid].reshape(3, 3), m.rotation, atol=1e-7)


def test_camera_renders_the_pinhole_image_of_the_mount():
    cfg = RobotConfig()
    model = robot_spec(cfg).compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    cam_cfg = cfg.sensors.cameras[0]
    mount, K = cam_cfg.mount.to_mount(), cam_cfg.intrinsics()
    cam = model.camera(f"spr/camera_{cam_cfg.name}")
    assert model.cam_fovy[cam.id] == pytest.approx(math.degrees(K.vfov), rel=1e-6)
    r_cam = data.cam_xmat[cam.id].reshape(3, 3)
    # a point 5 m ahead along the camera body x axis and 1 m to its left, projected both ways
    p_body = np.array([5.0, 1.0, -0.5])
    p_world = mount.translation + mount.rotation @ p_body
    # pinhole of CameraIntrinsics: optical = R_BODY_FROM_OPTICAL^T body
    po = R_BODY_FROM_OPTICAL.T @ p_body
    u_ref, v_ref = K.fx * po[0] / po[2] + K.cx, K.fy * po[1] / po[2] + K.cy
    # MuJoCo camera: looks along -z, +y up, fovy vertical
    pc = r_cam.T @ (p_world - data.cam_xpos[cam.id])
    f = (K.height / 2.0) / math.tan(math.radians(model.cam_fovy[cam.id]) / 2.0)
    u = f * pc[0] / -pc[2] + (K.width - 1) / 2.0
    v = -f * pc[1] / -pc[2] + (K.height - 1) / 2.0
    assert (u, v) == pytest.approx((u_ref, v_ref), abs=1e-6)


def test_ackermann_fit_is_within_a_tenth_of_a_degree():
    g = RobotConfig().geometry
    cl, _cr, worst = ackermann_polycoef(g.wheelbase, g.track, g.max_steer)
    assert math.degrees(worst) < 0.08  # over ±1.02·max_steer
    d = np.linspace(-g.max_steer, g.max_steer, 11)
    left, right = ackermann_angles(d, g.wheelbase, g.track)
    assert np.all(np.abs(left[d > 0]) > np.abs(right[d > 0]))  # turning left: left wheel is inner
    np.testing.assert_allclose(np.polyval(cl[::-1], d), left, atol=math.radians(0.08))


def test_flat_scene_attach_keeps_names_and_compiles():
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # attaching and compiling say nothing
        model = flat_scene_spec(RobotConfig()).compile()
    assert model.body("spr/chassis").id > 0 and model.geom("static/ground/0").id >= 0
    assert model.opt.timestep == 0.002


def test_generator_refuses_impossible_mass():
    cfg = validate(RobotConfig, {"geometry": {"mass": 10.0}})
    with pytest.raises(ConfigError, match="mass"):
        robot_xml(cfg)


def test_rendered_marker_lands_on_its_pinhole_pixel():
    """Render a red ball with MuJoCo and find it where CameraIntrinsics.from_fov projects it."""
    cam_cfg = CameraConfig(
        name="t",
        width=160,
        height=120,
        hfov_deg=80.0,
        mount=MountConfig(x=0.9, z=1.0, pitch_deg=20.0, yaw_deg=10.0),
    )
    cfg = RobotConfig(sensors=SensorsConfig(cameras=(cam_cfg,)))
    spec = flat_scene_spec(cfg)
    mount, K = cam_cfg.mount.to_mount(), cam_cfg.intrinsics()
    p_body = np.array([3.0, 0.5, 0.3])  # in the camera body frame (above the ground)
    p_world = mount.translation + mount.rotation @ p_body
    spec.worldbody.add_geom(
        type=mujoco.mjtGeom.mjGEOM_SPHERE,
        size=[0.12, 0, 0],
        pos=p_world,
        rgba=[1, 0, 0, 1],
        contype=0,
        conaffinity=0,
    )
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    try:
        renderer = mujoco.Renderer(model, K.height, K.width)
    except Exception as err:  # no GL on this machine
        pytest.skip(f"no offscreen GL: {err}")
    renderer.update_scene(data, camera="spr/camera_t")
    img = renderer.render().astype(int)
    renderer.close()
    red = img[..., 0] > img[..., 1] + 40
    assert red.sum() > 10
    vs, us = np.nonzero(red)
    po = R_BODY_FROM_OPTICAL.T @ p_body
    u_ref, v_ref = K.fx * po[0] / po[2] + K.cx, K.fy * po[1] / po[2] + K.cy
    assert abs(us.mean() - u_ref) < 1.0 and abs(vs.mean() - v_ref) < 1.0


def _inertia_at_the_rear_axle(common: bool) -> float:
    """Inertia [kg m²] that a torque meets at the rear axle of the robot held in the air, with rolling
    resistance and damping taken out: applied to the carrier by the motor (``common``: both wheels turn
    together), or to the two wheels against each other (the differential's own motion)."""
    import re

    cfg = RobotConfig()
    xml = re.sub(r'(frictionloss|damping)="[^"]*"', r'\1="0"', robot_xml(cfg, prefix=""))
    spec = mujoco.MjSpec()
    spec.option.timestep = 0.001
    robot = mujoco.MjSpec.from_string(xml)
    robot.delete(robot.body("chassis").first_joint())  # the chassis held: no freejoint
    spec.attach(robot, prefix="spr/", frame=spec.worldbody.add_frame(pos=[0, 0, 1.0]))
    model = spec.compile()
    data = mujoco.MjData(model)
    left, right = model.joint("spr/wheel_rl").dofadr[0], model.joint("spr/wheel_rr").dofadr[0]
    n, tau = 100, 5.0
    for _ in range(n):
        if common:
            data.ctrl[model.actuator("spr/drive").id] = tau / (
                cfg.drive.torque_constant * cfg.drive.gear_ratio
            )
        else:
            data.qfrc_applied[left], data.qfrc_applied[right] = tau, -tau
        mujoco.mj_step(model, data)
    t = n * model.opt.timestep
    rate = (
        0.5 * (data.qvel[left] + data.qvel[right]) if common else 0.5 * (data.qvel[left] - data.qvel[right])
    )
    return tau / (rate / t)


def test_open_differential_inertia():
    """The motor sees its rotor reflected through the gear plus both wheels when they turn together; when
    they turn against each other the rotor stays still and each wheel meets only its own inertia."""
    cfg = RobotConfig()
    rotor = cfg.drive.motor_inertia * cfg.drive.gear_ratio**2
    wheel = WHEEL_MASS * 2.0 * cfg.geometry.tire_radius**2 / 5.0  # the ellipsoid tyre about its axle
    assert _inertia_at_the_rear_axle(common=True) == pytest.approx(rotor + 2.0 * wheel, rel=0.01)
    assert _inertia_at_the_rear_axle(common=False) == pytest.approx(wheel, rel=0.01)
