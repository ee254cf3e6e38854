"""LiDAR and LRF: true range within noise, self-exclusion, dropouts, intensity on paint vs asphalt, determinism."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import pytest

from robot.config import LidarConfig, LrfConfig, RobotConfig, SensorsConfig
from sim.bench.sensors import sensor_rig_xml
from sim.sensors.factory import make_sensors
from sim.sensors.lidar import LidarSensor, beam_angles
from sim.sensors.lrf import IntensityModel, LrfSensor, geom_reflectivity

WALL_FACE = 6.0  # [m] world x of the front wall's face
BACK_FACE = -4.0  # [m] world x of the back wall's face
STRIPE_Y, STRIPE_HW = 1.0, 0.06  # painted line along x, left of the robot

# A robot part in the LiDAR plane behind the sensor, on another body than the chassis (a "mast").
MAST = '<body name="spr/mast" pos="0.2 0 0"><geom name="spr/mast" type="box" pos="0 0 1.0" size="0.05 0.05 0.2"/></body>'


def _cfg(**lidar) -> RobotConfig:
    return RobotConfig(sensors=SensorsConfig(cameras=(), lidar=LidarConfig(**lidar)))


def _model(cfg: RobotConfig) -> tuple[mujoco.MjModel, mujoco.MjData]:
    xml = f"""<mujoco><worldbody>
<geom name="static/ground/0" type="plane" size="50 50 0.1"/>
<geom name="marking/0" type="box" pos="3 {STRIPE_Y} 0.002" size="8 {STRIPE_HW} 0.002"/>
<geom name="static/building/0" type="box" pos="{WALL_FACE + 0.2} 0 2" size="0.2 30 2"/>
<geom name="static/building/1" type="box" pos="{BACK_FACE - 0.2} 0 2" size="0.2 30 2"/>
<body name="vehicle/0" pos="2 -3 0"><geom name="vehicle/0/body" type="box" pos="0 0 0.7" size="2 0.9 0.6"/>
  <geom name="vehicle/0/plate" type="box" pos="2.01 0 0.5" size="0.01 0.25 0.06"/></body>
{sensor_rig_xml(cfg, extra_xml=MAST)}
</worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data


def test_beam_layouts():
    amin, inc, n = beam_angles(360.0, 0.5)
    assert n == 720 and np.isclose(amin, -np.pi) and np.isclose(amin + inc * n, np.pi)
    amin, inc, n = beam_angles(270.0, 0.25)
    assert (
        n == 1081
        and np.isclose(amin, -np.radians(135.0))
        and np.isclose(amin + inc * (n - 1), np.radians(135.0))
    )


def test_lidar_wall_range_within_3_sigma_and_self_exclusion():
    cfg = _cfg(dropout_prob=0.0, range_noise_std=0.01)
    model, data = _model(cfg)
    lidar = LidarSensor(model, cfg.sensors.lidar, np.random.default_rng(0))
    scan = lidar.sample(model, data, 0.5)
    assert (
        scan.frame == "lidar"
        and scan.stamp == 0.5
        and scan.ranges.dtype == np.float32
        and len(scan.ranges) == 720
    )
    assert scan.intensities is None and scan.mount == cfg.sensors.lidar.mount.to_mount()
    x0 = cfg.sensors.lidar.mount.x
    a = scan.angles
    fwd = np.abs(a) < np.radians(30)
    true_fwd = (WALL_FACE - x0) / np.cos(a[fwd])
    sigma = cfg.sensors.lidar.range_noise_std
    i0 = int(np.argmin(np.abs(a)))
    assert abs(scan.ranges[i0] - (WALL_FACE - x0)) < 3 * sigma  # the beam at the wall, within 3σ
    assert np.all(np.abs(scan.ranges[fwd] - true_fwd) < 4.5 * sigma)  # the whole fan: 120 beams, so 4.5σ
    # Straight back: the mast (robot, another body) is skipped and the back wall is seen behind it.
    back = np.abs(np.abs(a) - np.pi) < np.radians(1.0)
    assert np.all(np.abs(scan.ranges[back] - (x0 - BACK_FACE)) < 3 * sigma + 1e-3)
    # Many scans: unbiased, σ as configured.
    r = np.array([lidar.sample(model, data, 0.0).ranges[i0] for _ in range(400)], dtype=float)
    assert abs(r.mean() - (WALL_FACE - x0)) < 3 * sigma / np.sqrt(len(r))
    assert 0.85 * sigma < r.std() < 1.15 * sigma


def test_lidar_dropouts_and_out_of_range_are_nan():
    cfg = _cfg(dropout_prob=0.2, range_max=8.0)
    model, data = _model(cfg)
    lidar = LidarSensor(model, cfg.sensors.lidar, np.random.default_rng(1))
    a = lidar.sample(model, data, 0.0).angles
    # Left beams (+90°) run parallel to the walls with nothing to hit: no return.
    side = np.abs(a - np.pi / 2) < np.radians(5)
    fwd = np.abs(a) < np.radians(20)
    nan_fwd, nan_side = [], []
    for _ in range(50):
        s = lidar.sample(model, data, 0.0)
        nan_fwd.append(np.isnan(s.ranges[fwd]).mean())
        nan_side.append(np.isnan(s.ranges[side]).mean())
        assert np.all(
            np.isnan(s.ranges) | ((s.ranges >= s.range_min - 0.05) & (s.ranges <= s.range_max + 0.05))
        )
    assert abs(np.mean(nan_fwd) - 0.2) < 0.03  # binomial: 50 scans x 81 beams
    assert np.mean(nan_side) == 1.0


def _lrf(cfg_kw=None, intensity=IntensityModel()):
    cfg = RobotConfig(sensors=SensorsConfig(cameras=(), lrf=LrfConfig(**(cfg_kw or {}))))
    model, data = _model(cfg)
    return (
        model,
        data,
        cfg.sensors.lrf,
        LrfSensor(model, cfg.sensors.lrf, np.random.default_rng(2), intensity),
    )


def _hit_points(scan) -> np.ndarray:
    """Beam hits (N,3) in base_link from ranges/angles through the scan's mount."""
    a = scan.angles
    local = np.column_stack([np.cos(a), np.sin(a), np.zeros_like(a)]) * scan.ranges[:, None]
    return local @ scan.mount.rotation.T + scan.mount.translation


def test_lrf_scan_plane_ranges_and_intensity_paint_vs_asphalt():
    model, data, c, lrf = _lrf()
    scan = lrf.sample(model, data, 0.0)
    assert scan.frame == "lrf" and len(scan.ranges) == 1081 and scan.intensities.shape == scan.ranges.shape
    pts = _hit_points(scan)
    ok = ~np.isnan(scan.ranges)
    # The scan plane is perpendicular to the driving direction: every hit at x = mount x.
    assert np.allclose(pts[ok, 0], c.mount.x, atol=1e-3)
    # Straight down hits the ground within 3σ.
    down = int(np.argmin(np.abs(scan.angles)))  # the default mount centres the fan straight down
    assert abs(scan.ranges[down] - c.mount.z) < 3 * c.range_noise_std
    ground = ok & (np.abs(pts[:, 2]) < 0.05)
    on_paint = ground & (np.abs(pts[:, 1] - STRIPE_Y) < STRIPE_HW - 0.02)
    beside = ground & (np.abs(np.abs(pts[:, 1] - STRIPE_Y) - 0.25) < 0.15)
    assert on_paint.sum() >= 3 and beside.sum() >= 10
    inten = scan.intensities
    assert inten[on_paint].min() > inten[beside].max()
    assert inten[on_paint].mean() > 2.0 * inten[beside].mean()
    assert np.all((inten >= 0) & (inten <= 1)) and np.all(inten[~ok] == 0)


def test_lrf_intensity_falls_with_range_and_incidence_and_is_overridable():
    model, data, _, lrf = _lrf()
    dist, gid, normal, dirs, _ = lrf.caster.cast(model, data)
    clean = lrf.true_intensity(dist, gid, normal, dirs)
    asphalt = gid == mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "static/ground/0")
    a = lrf.angle_min + lrf.angle_increment * np.arange(len(dist))
    # On the asphalt to the left (beam angle from 0 = down towards 90° = left): farther and more grazing -> weaker.
    left = asphalt & (a > 0) & (a < np.pi / 2)
    order = np.argsort(dist[left])
    assert np.all(np.diff(clean[left][order]) < 0)
    # Same surface, same incidence, different range: falls with range.
    same = np.full(3, gid[left][0])
    n = np.tile([0.0, 0.0, 1.0], (3, 1))
    d = np.tile([0.0, 0.0, -1.0], (3, 1))
    v = lrf.true_intensity(np.array([1.0, 5.0, 20.0]), same, n, d)
    assert v[0] > v[1] > v[2] > 0
    rho = dict(
        zip((model.geom(g).name for g in range(model.ngeom)), geom_reflectivity(model, IntensityModel()))
    )
    assert rho["vehicle/0/plate"] > rho["marking/0"] > rho["static/ground/0"] > rho["vehicle/0/body"]
    painted_dark = IntensityModel(table=(("marking/*", 0.05),))
    model2, data2, _, lrf2 = _lrf(intensity=painted_dark)
    s2 = lrf2.sample(model2, data2, 0.0)
    pts = _hit_points(s2)
    ground = ~np.isnan(s2.ranges) & (np.abs(pts[:, 2]) < 0.05)
    on_paint = ground & (np.abs(pts[:, 1] - STRIPE_Y) < STRIPE_HW - 0.02)
    beside = ground & (np.abs(np.abs(pts[:, 1] - STRIPE_Y) - 0.25) < 0.15)
    assert s2.intensities[on_paint].mean() < s2.intensities[beside].mean()


def test_lrf_robot_body_not_seen():
    model, data, _c, lrf = _lrf({"range_noise_std": 0.0})
    _dist, gid, _, _, _ = lrf.caster.cast(model, data)
    names = {model.geom(int(g)).name for g in gid if g >= 0}
    assert not any(n.startswith("spr/") for n in names)
    assert "marking/0" in names and "static/ground/0" in names


@pytest.mark.parametrize("seed", [3])
def test_factory_children_are_deterministic_and_independent(seed):
    cfg = RobotConfig(sensors=SensorsConfig(cameras=()))
    model, data = _model(cfg)
    runs = []
    for s in (seed, seed, seed + 1):
        sensors = make_sensors(model, cfg, np.random.default_rng(s))
        assert [x.field for x in sensors] == ["lidar", "lrf"]
        assert sensors[0].period == pytest.approx(0.1) and sensors[1].period == pytest.approx(0.025)
        runs.append([x.sample(model, data, 0.0) for x in sensors])
    assert all(np.array_equal(a.ranges, b.ranges, equal_nan=True) for a, b in zip(runs[0], runs[1]))
    assert np.array_equal(runs[0][1].intensities, runs[1][1].intensities)
    assert not np.array_equal(runs[0][0].ranges, runs[2][0].ranges, equal_nan=True)
    # Disabling the LiDAR leaves the LRF's noise stream unchanged.
    no_lidar = cfg.model_copy(
        update={"sensors": cfg.sensors.model_copy(update={"lidar": LidarConfig(enabled=False)})}
    )
    only = make_sensors(model, no_lidar, np.random.default_rng(seed))
    assert [x.field for x in only] == ["lrf"]
    assert np.array_equal(only[0].sample(model, data, 0.0).ranges, runs[0][1].ranges, equal_nan=True)


def test_robot_model_never_sees_itself():
    """On sim.world.robot_model's multi-body robot (chassis, knuckles, wheels), no beam returns a robot geom."""

    robot_model = pytest.importorskip("sim.world.robot_model")
    cfg = RobotConfig(sensors=SensorsConfig(cameras=()))
    spec = mujoco.MjSpec.from_string(
        f"""<mujoco><worldbody><geom name="static/ground/0" type="plane" size="50 50 0.1"/>
<geom name="marking/0" type="box" pos="3 {STRIPE_Y} 0.002" size="8 {STRIPE_HW} 0.002"/>
<geom name="static/building/0" type="box" pos="{WALL_FACE + 0.2} 0 2" size="0.2 30 2"/>
<geom name="static/building/1" type="box" pos="{BACK_FACE - 0.2} 0 2" size="0.2 30 2"/></worldbody></mujoco>"""
    )
    robot_model.attach_robot(spec, cfg, spec.worldbody.add_frame(pos=[0.0, 0.0, 0.0]))
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    robot = {
        g
        for g in range(model.ngeom)
        if model.body(int(model.body_rootid[model.geom_bodyid[g]])).name == "spr/chassis"
    }
    assert len(robot) > 3
    for s in make_sensors(model, cfg, np.random.default_rng(0)):
        _dist, gid, _, _, _ = s.caster.cast(model, data)
        assert not robot & set(gid[gid >= 0].tolist()), s.name
        assert (gid >= 0).sum() > 100


def test_lidar_sees_paint_as_ground_lrf_sees_paint():
    """With the markings alone in sim.world.mjcf.MARKING_GROUP, the LiDAR's caster drops that group (a beam on
    paint returns the plane's range); the LRF's caster, which needs the paint's reflectivity, keeps it."""
    from sim.sensors.lidar import PlanarRayCaster
    from sim.world.mjcf import MARKING_GROUP

    cfg = _cfg(mount={"x": 0.6, "z": 1.08, "roll_deg": -47.2})  # left beams reach the ground at the stripe
    xml = f"""<mujoco><worldbody>
<geom name="static/ground/0" type="plane" size="50 50 0.1"/>
<geom name="marking/0" type="box" pos="3 {STRIPE_Y} 0.002" size="8 {STRIPE_HW} 0.002" group="{MARKING_GROUP}"/>
{sensor_rig_xml(cfg)}
</worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    marking = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "marking/0")
    lidar = LidarSensor(model, cfg.sensors.lidar, np.random.default_rng(0)).caster
    keep = PlanarRayCaster(model, "spr/lidar", -np.pi, 2 * np.pi / lidar.n, lidar.n, 30.0)
    assert lidar.geomgroup is not None and lidar.geomgroup[MARKING_GROUP] == 0
    d_lidar, g_lidar, n_lidar, dirs, origin = lidar.cast(model, data)
    d_keep, g_keep, _, _, _ = keep.cast(model, data)
    assert n_lidar is None
    on_paint = g_keep == marking
    assert on_paint.sum() > 5
    assert (g_lidar[on_paint] == 0).all()  # the plane
    hit = origin + d_lidar[on_paint, None] * dirs[on_paint]
    assert np.allclose(hit[:, 2], 0.0, atol=1e-9)
    assert np.all(d_lidar[on_paint] > d_keep[on_paint])
