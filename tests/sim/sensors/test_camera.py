"""Camera sensor: projection convention (IPM-grade), distortion, depth noise model, renderer reuse, determinism."""

from __future__ import annotations

import os
import warnings

os.environ.setdefault("MUJOCO_GL", "egl")

import cv2
import mujoco
import numpy as np
import pytest

from perception.geometry import R_BODY_FROM_OPTICAL, Mount
from robot.config import CameraConfig, MountConfig, RobotConfig, SensorsConfig
from sim.bench.sensors import sensor_rig_xml
from sim.sensors.camera import CameraSensor, DepthNoiseModel, mount_to_mujoco_camera
from sim.sensors.labels import LabelClass

STRIPE_Z = 0.004  # [m] top of the painted stripe boxes

# Stripes (centre x, centre y, half length, half width, yaw [rad]) in the world; the rig sits at the origin.
STRIPES = [
    (3.0, 0.4, 1.2, 0.05, 0.0),
    (3.2, -0.9, 0.9, 0.06, 0.6),
    (1.2, -2.3, 0.8, 0.05, -0.3),
    (2.2, 3.0, 1.0, 0.05, 1.2),
]

CAMS = (
    CameraConfig(name="front", noise_std=0.0),
    CameraConfig(
        name="side",
        noise_std=0.0,
        mount=MountConfig(x=0.5, y=-0.2, z=0.9, roll_deg=4.0, pitch_deg=25.0, yaw_deg=-70.0),
    ),
    CameraConfig(
        name="fisheyeish",
        noise_std=0.0,
        width=320,
        height=240,
        hfov_deg=100.0,
        distortion=(-0.12, 0.02, 0.0, 0.0, 0.0),
        mount=MountConfig(x=0.8, y=0.2, z=1.1, roll_deg=-3.0, pitch_deg=35.0, yaw_deg=40.0),
    ),
    CameraConfig(
        name="depth", noise_std=0.0, width=160, height=120, depth=True, mount=MountConfig(x=0.5, z=1.0)
    ),
)


def _cfg(cams=CAMS) -> RobotConfig:
    return RobotConfig(sensors=SensorsConfig(cameras=cams))


def _scene(cfg: RobotConfig, wall_x: float = 9.0, rig: bool = True) -> str:
    geoms = []
    for i, (x, y, hl, hw, yaw) in enumerate(STRIPES):
        geoms.append(
            f'<geom name="marking/{i}" type="box" pos="{x} {y} {STRIPE_Z / 2}" size="{hl} {hw} {STRIPE_Z / 2}" '
            f'euler="0 0 {np.degrees(yaw)}" rgba="1 1 1 1"/>'
        )
    return f"""<mujoco><visual><global offwidth="640" offheight="480"/></visual><worldbody>
<light directional="true" pos="0 0 10" dir="0.3 0.2 -1"/>
<geom name="static/ground/0" type="plane" size="50 50 0.1" rgba="0.3 0.3 0.3 1"/>
{"".join(geoms)}
<body name="wall"><geom name="static/building/0" type="box" pos="{wall_x} 0 3" size="0.1 20 3" rgba="0.6 0.5 0.4 1"/></body>
<body name="vehicle/0" pos="4 -4 0"><geom name="vehicle/0/body" type="box" pos="0 0 0.7" size="2 0.9 0.5" rgba="0.8 0.1 0.1 1"/></body>
{sensor_rig_xml(cfg) if rig else ""}
</worldbody></mujoco>"""


@pytest.fixture(scope="module")
def world():
    cfg = _cfg()
    model = mujoco.MjModel.from_xml_string(_scene(cfg))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    sensors = {c.name: CameraSensor(model, c, np.random.default_rng(1)) for c in cfg.sensors.cameras}
    yield model, data, sensors
    for s in sensors.values():
        s.close()


def _project(points_base: np.ndarray, mount: Mount, cam: CameraSensor) -> np.ndarray:
    """(N,3) base_link points -> (N,2) pixels through Mount + R_BODY_FROM_OPTICAL + intrinsics (with distortion)."""
    body = (points_base - mount.translation) @ mount.rotation  # R^T p
    opt = body @ R_BODY_FROM_OPTICAL  # R_BO^T p
    intr = cam.intrinsics
    uv, _ = cv2.projectPoints(opt.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), intr.K, np.asarray(intr.dist))
    return uv.reshape(-1, 2)


def _stripe_corners(x, y, hl, hw, yaw) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    loc = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
    xy = np.array([x, y]) + loc @ np.array([[c, s], [-s, c]])
    return np.column_stack([xy, np.full(4, STRIPE_Z)])


def test_mount_to_mujoco_camera_convention():
    m = Mount(0.9, 0.1, 1.0, 0.05, 0.5, -0.3)
    pos, quat = mount_to_mujoco_camera(m)
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, quat)
    rot = rot.reshape(3, 3)
    assert np.allclose(pos, m.translation)
    # MuJoCo camera looks along its -z: that must be the body x (optical z) axis; its +y is the image up.
    assert np.allclose(-rot[:, 2], m.rotation[:, 0], atol=1e-9)
    assert np.allclose(rot[:, 1], -(m.rotation @ R_BODY_FROM_OPTICAL)[:, 1], atol=1e-9)


def _check_markings_2px(model, data, cam: CameraSensor) -> int:
    """Project every fully visible stripe through the config mount/intrinsics; compare with the labels."""
    lab = cam.label_image(model, data)
    h, w = lab.classes.shape
    chassis = data.body("spr/chassis")
    rot_wb, pos_wb = chassis.xmat.reshape(3, 3), chassis.xpos
    checked = 0
    for i, st in enumerate(STRIPES):
        corners = _stripe_corners(*st)
        # Sample the stripe outline densely (edges are straight on the ground, curved in distorted images).
        t = np.linspace(0.0, 1.0, 60)[:, None]
        outline_w = np.vstack([corners[k] + t * (corners[(k + 1) % 4] - corners[k]) for k in range(4)])
        outline = (outline_w - pos_wb) @ rot_wb  # world -> base_link
        in_front = ((outline - cam.mount.translation) @ cam.mount.rotation)[:, 0] > 0.2
        if not in_front.all():
            continue
        uv = _project(outline, cam.mount, cam)
        inside = (uv[:, 0] > 3) & (uv[:, 0] < w - 4) & (uv[:, 1] > 3) & (uv[:, 1] < h - 4)
        if inside.mean() < 0.99:
            continue  # stripe not fully visible in this camera
        poly = np.zeros((h, w), np.uint8)
        cv2.fillPoly(poly, [np.round(uv * 16).astype(np.int32)], 1, shift=4)
        mine = lab.mask(f"marking/{i}")
        assert mine.sum() > 30, f"{cam.name}: marking/{i} hardly visible"
        k5 = np.ones((5, 5), np.uint8)  # 2 px in every direction
        grown = cv2.dilate(poly, k5).astype(bool)
        shrunk = cv2.erode(poly, k5).astype(bool)
        assert not (mine & ~grown).any(), (
            f"{cam.name}: marking/{i} pixels more than 2 px outside the projection"
        )
        assert not (shrunk & ~mine).any(), f"{cam.name}: projection interior not labelled marking/{i}"
        assert (lab.classes[mine] == LabelClass.MARKING).all()
        checked += 1
    return checked


@pytest.mark.parametrize("name", ["front", "side", "fisheyeish"])
def test_projected_markings_match_label_image_within_2px(world, name):
    model, data, sensors = world
    assert _check_markings_2px(model, data, sensors[name]) >= 1


def test_robot_model_cameras_follow_the_convention():
    """The same 2 px check on the robot model of sim.world.robot_model (its cameras, its chassis pose)."""
    robot_model = pytest.importorskip("sim.world.robot_model")
    cfg = _cfg(CAMS[:2])
    spec = mujoco.MjSpec.from_string(_scene(cfg, rig=False))
    robot_model.attach_robot(spec, cfg, spec.worldbody.add_frame(pos=[0.0, 0.0, 0.0]))
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    for c in cfg.sensors.cameras:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # a pose that differs from the mount warns in CameraSensor
            cam = CameraSensor(model, c, np.random.default_rng(0))
        try:
            assert _check_markings_2px(model, data, cam) >= 1
        finally:
            cam.close()


def test_distorted_image_has_no_black_border(world):
    model, data, sensors = world
    img = sensors["fisheyeish"].sample(model, data, 0.0).image
    assert img.shape == (240, 320, 3)
    # Barrel distortion squeezes a wider pinhole view in: the lower corners (ground) must be rendered, not
    # border black, and every distorted pixel must come from inside the (wider) pinhole render.
    for r, c in ((-1, 0), (-1, -1)):
        assert img[r, c].min() > 20
    cam = sensors["fisheyeish"]
    src = cam.render_intrinsics
    assert src.width > 320 and src.height > 240
    assert cam._map_x.min() >= 0 and cam._map_x.max() <= src.width - 1
    assert cam._map_y.min() >= 0 and cam._map_y.max() <= src.height - 1


def test_image_carries_intrinsics_extrinsics_and_photometrics(world):
    model, data, _ = world
    base = CameraConfig(name="front", noise_std=0.0)
    quiet = CameraSensor(model, base, np.random.default_rng(0))
    bright = CameraSensor(model, base.model_copy(update={"exposure": 1.5}), np.random.default_rng(0))
    noisy = CameraSensor(model, base.model_copy(update={"noise_std": 5.0}), np.random.default_rng(0))
    try:
        a = quiet.sample(model, data, 1.25)
        assert (
            a.stamp == 1.25
            and a.name == "front"
            and a.image.dtype == np.uint8
            and a.image.shape == (480, 640, 3)
        )
        assert a.intrinsics == base.intrinsics() and a.extrinsics == base.mount.to_mount() and a.depth is None
        b = bright.sample(model, data, 0.0).image.astype(float)
        dark = a.image < 150
        assert np.allclose(b[dark], np.clip(np.rint(1.5 * a.image[dark]), 0, 255), atol=1.0)
        n = noisy.sample(model, data, 0.0).image.astype(float) - a.image
        mid = (a.image > 30) & (a.image < 220)
        assert abs(n[mid].std() - 5.0) < 0.3 and abs(n[mid].mean()) < 0.2
    finally:
        for s in (quiet, bright, noisy):
            s.close()


@pytest.mark.parametrize("name", ["depth", "fisheyeish"])
@pytest.mark.parametrize("msaa", [0, 4])
def test_single_pass_rgbd_equals_separate_passes(world, name, msaa, monkeypatch):
    """One lit pass gives the depth of MuJoCo's depth pass without multisampling; with it (a resolved
    sample sits off the pixel centre) render_rgbd renders twice, so the result is the same either way."""
    model, data, sensors = world
    cam = CameraSensor(model, sensors[name].cfg, np.random.default_rng(0), msaa_samples=msaa)
    passes = []
    real = mujoco.mjr_render
    monkeypatch.setattr(mujoco, "mjr_render", lambda *a: (passes.append(1), real(*a)))
    try:
        rgb, depth = cam.render_rgbd(data)
        assert len(passes) == (1 if msaa == 0 else 2)
        assert np.array_equal(rgb, cam.render_rgb(data))
        ref = cam.render_depth(data)
        near = (ref > 0.1) & (ref < 12.0)  # geometry in range (the sky differs: far plane vs skybox)
        assert near.mean() > 0.5
        assert np.allclose(depth[near], ref[near], rtol=1e-5, atol=1e-5)
        assert not np.shares_memory(rgb, cam._rgb_src)
    finally:
        cam.close()


def test_one_renderer_per_camera_reused(world, monkeypatch):
    model, data, _ = world
    made = []
    real = mujoco.Renderer

    def counting(*args, **kw):
        r = real(*args, **kw)
        made.append(r)
        return r

    monkeypatch.setattr(mujoco, "Renderer", counting)
    cfg = CameraConfig(name="depth", width=160, height=120, depth=True, mount=MountConfig(x=0.5, z=1.0))
    cam = CameraSensor(model, cfg, np.random.default_rng(0))
    try:
        frames = [cam.sample(model, data, 0.1 * k) for k in range(3)]
        cam.label_image(model, data)
        assert len(made) == 1 and cam.renderer is made[0]
        # Frames do not alias each other's buffers.
        assert frames[0].image is not frames[1].image and not np.shares_memory(
            frames[0].image, frames[1].image
        )
        assert not np.shares_memory(frames[0].depth, frames[1].depth)
    finally:
        cam.close()


def test_seeded_noise_is_deterministic(world):
    model, data, _ = world
    cfg = CameraConfig(
        name="depth", width=160, height=120, depth=True, noise_std=3.0, mount=MountConfig(x=0.5, z=1.0)
    )
    outs = []
    for seed in (5, 5, 6):
        cam = CameraSensor(model, cfg, np.random.default_rng(seed))
        f = [cam.sample(model, data, 0.0) for _ in range(2)]
        cam.close()
        outs.append(f)
    assert all(
        np.array_equal(x.image, y.image) and np.array_equal(x.depth, y.depth)
        for x, y in zip(outs[0], outs[1])
    )
    assert not np.array_equal(outs[0][0].image, outs[2][0].image)
    assert not np.array_equal(outs[0][0].image, outs[0][1].image)  # fresh noise each frame


def test_depth_is_planar_and_noise_grows_with_range_as_specified():
    """Wall facing the depth camera at several distances: σ(z) fits 1.4 % at 4 m and 3.4 % at 8 m."""
    cfg = _cfg(
        (
            CameraConfig(
                name="depth",
                noise_std=0.0,
                width=160,
                height=120,
                depth=True,
                mount=MountConfig(x=0.5, z=1.0),
            ),
        )
    )
    model = mujoco.MjModel.from_xml_string(_scene(cfg, wall_x=5.0))
    data = mujoco.MjData(model)
    cam = CameraSensor(model, cfg.sensors.cameras[0], np.random.default_rng(3))
    wall = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "static/building/0")
    dm = cam.depth_model
    zs, sig = [], []
    try:
        for z_true in (2.0, 3.0, 4.0, 6.0, 8.0):
            model.geom_pos[wall, 0] = 0.5 + z_true + 0.1  # wall face at z_true in front of the camera
            mujoco.mj_forward(model, data)
            clean = cam.render_depth(data)
            band = clean[30:50, 20:140]  # rows looking at the wall above the horizon
            assert np.allclose(band, z_true, atol=2e-3 * z_true), "rendered depth must be planar z-depth"
            err = []
            for _ in range(4):
                noisy = cam.depth_noise(clean)[30:50, 20:140]
                ok = noisy > 0
                err.append(noisy[ok] - band[ok])
            err = np.concatenate(err)
            assert len(err) > 3000
            assert abs(err.mean() - dm.bias(z_true)) < 4 * dm.sigma(z_true) / np.sqrt(len(err)) + 1e-3
            zs.append(z_true)
            sig.append(err.std())
        zs, sig = np.array(zs), np.array(sig)
        rel = dict(zip(zs, sig / zs))
        assert abs(rel[4.0] - 0.014) < 0.0015 and abs(rel[8.0] - 0.034) < 0.003
        slope = np.polyfit(np.log(zs), np.log(sig), 1)[0]  # σ ∝ z^p
        assert 2.0 < slope < 2.6
        assert np.all(np.diff(sig) > 0)
    finally:
        cam.close()


def test_depth_invalid_pixels():
    rng = np.random.default_rng(0)
    model = mujoco.MjModel.from_xml_string(_scene(_cfg((CAMS[3],))))
    cam = CameraSensor(model, CAMS[3], rng, depth_model=DepthNoiseModel(dropout_prob=0.0))
    try:
        z = np.full((120, 160), 3.0, np.float32)
        z[:, 80:] = 5.0  # a depth edge
        z[:10] = 20.0  # beyond z_max
        z[10:20] = 0.2  # closer than z_min
        out = cam.depth_noise(z)
        assert (out[:20] == 0).all()
        assert (out[30:, 79:81] == 0).all(), "flying pixels at the depth edge must be invalid"
        assert (out[30:, 5:70] > 0).all() and (out[30:, 90:150] > 0).all()
        # Grazing: a plane whose normal is 80° off the optical axis (edge test disabled to isolate it).
        graze_cam = CameraSensor(
            model, CAMS[3], rng, depth_model=DepthNoiseModel(dropout_prob=0.0, edge_rel_jump=10.0)
        )
        intr = graze_cam.intrinsics
        xn = (np.arange(160) - intr.cx)[None, :] / intr.fx
        yn = (np.arange(120) - intr.cy)[:, None] / intr.fy
        a = np.radians(80.0)
        denom = np.broadcast_to(np.cos(a) - np.sin(a) * yn, (120, 160))
        zg = np.where(denom > 0.05, 0.5 / np.maximum(denom, 0.05), 0.0).astype(np.float32)
        cos_inc = denom / np.sqrt(1 + xn**2 + yn**2)
        outg = graze_cam.depth_noise(zg)
        graze_cam.close()
        sel = (zg > 0.45) & (zg < 5.5)
        sel[:, :2] = sel[:, -2:] = False
        assert (outg[sel & (cos_inc < 0.12)] == 0).all() and (sel & (cos_inc < 0.12)).sum() > 100
        assert (outg[sel & (cos_inc > 0.18)] > 0).all() and (sel & (cos_inc > 0.18)).sum() > 1000
        # Far pixels are dropped more often than near ones.
        far = (cam.depth_noise(np.full((120, 160), 10.0, np.float32)) == 0).mean()
        near = (cam.depth_noise(np.full((120, 160), 2.0, np.float32)) == 0).mean()
        assert far > 0.2 and near < 0.01
    finally:
        cam.close()


def _reference_depth_noise(cam: CameraSensor, depth: np.ndarray) -> np.ndarray:
    """The depth model written plainly (np.gradient, full-size temporaries), same banks and offsets."""
    from sim.sensors.camera import _LUT_STEP

    m = cam.depth_model
    z = np.asarray(depth, dtype=np.float32)
    if getattr(cam, "_dnoise_len", None) != z.size:
        cam._depth_tables(z.shape)  # the same banks, drawn from the generator at the same point
    valid = (z >= m.z_min) & (z <= m.z_max)
    jump = np.zeros_like(valid)
    thr = np.float32(m.edge_rel_jump)
    dzx = np.abs(z[:, 1:] - z[:, :-1]) > thr * np.minimum(z[:, 1:], z[:, :-1])
    dzy = np.abs(z[1:, :] - z[:-1, :]) > thr * np.minimum(z[1:, :], z[:-1, :])
    jump[:, 1:] |= dzx
    jump[:, :-1] |= dzx
    jump[1:, :] |= dzy
    jump[:-1, :] |= dzy
    gu = np.gradient(z, axis=1) * np.float32(cam.intrinsics.fx)
    gv = np.gradient(z, axis=0) * np.float32(cam.intrinsics.fy)
    nz = gu * cam._xn + gv * cam._yn + z
    grazing = z * z < np.float32(m.grazing_cos**2) * (gu * gu + gv * gv + nz * nz) * cam._r2
    idx = (np.minimum(np.maximum(z, 0.0), m.z_max + _LUT_STEP) * np.float32(1.0 / _LUT_STEP)).astype(np.int32)
    u = cam._bank(cam._dbank_uniform, z.shape)  # same generator calls in the same order
    keep = valid & ~jump & ~grazing & (u >= cam._lut_pdrop[idx])
    noisy = cam._lut_sigma[idx] * cam._bank(cam._dbank_normal, z.shape) + cam._lut_bias[idx] + z
    noisy = np.rint(noisy * np.float32(1.0 / m.quantum)) * np.float32(m.quantum)
    return np.maximum(noisy, 0.0) * keep


def test_depth_noise_matches_plain_reference(world):
    """The in-place depth_noise equals the plain formulas (same seeds) on a rendered and a synthetic image."""
    model, data, _ = world
    cfg = CameraConfig(name="depth", width=160, height=120, depth=True, mount=MountConfig(x=0.5, z=1.0))
    cams = [CameraSensor(model, cfg, np.random.default_rng(s)) for s in (11, 11)]
    try:
        rendered = cams[0].render_depth(data)
        yy, xx = np.mgrid[0:120, 0:160]
        synthetic = (2.0 + 0.05 * xx + 3.0 * (yy > 60) + 0.3 * np.sin(xx / 7.0)).astype(np.float32)
        synthetic[:5] = 20.0
        synthetic[5:9, :40] = 0.1
        for z in (rendered, synthetic, rendered):
            new, ref = cams[0].depth_noise(z), _reference_depth_noise(cams[1], z)
            assert ((new > 0) & (ref > 0)).sum() > 1000
            # Only the 1-pixel border may differ (gradient border rule); this implementation matches it too.
            assert np.array_equal(new[1:-1, 1:-1], ref[1:-1, 1:-1])
            assert np.mean(new != ref) < 0.05
    finally:
        for c in cams:
            c.close()
