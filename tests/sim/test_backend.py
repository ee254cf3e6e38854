import hashlib
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from perception.geometry import Pose2
from robot.config import ConfigError, RobotConfig, validate
from robot.hal import ActuatorCommand, DriveMode, Robot
from robot.lowlevel import LowLevelController
from sim.backend import SimRobot, SimulationUnstable
from sim.world.robot_model import SCENE_XML_PATH, ackermann_angles

ROOT = Path(__file__).resolve().parents[2]


def _robot(cfg=None, seed=0, **kw):
    return SimRobot(
        SCENE_XML_PATH, cfg or RobotConfig(), np.random.default_rng(seed), origin=(45.5, -73.6), **kw
    )


def _drive(robot, ll, speed_sp, steer_sp, seconds, record=None):
    t_end = robot.clock() + seconds
    while robot.clock() < t_end - 1e-9:
        robot.sleep_until(ll.next_update_time())
        now = robot.clock()
        robot.send(ll.update(robot.read(), speed_sp, steer_sp, now))
        if record is not None:
            record.append(robot.ground_truth())


def _fit_circle(xy):
    """Algebraic (Kåsa) circle fit: centre (a, b), radius."""
    x, y = xy[:, 0], xy[:, 1]
    A = np.column_stack([x, y, np.ones_like(x)])
    sol, *_ = np.linalg.lstsq(A, x**2 + y**2, rcond=None)
    a, b = sol[0] / 2, sol[1] / 2
    return a, b, math.sqrt(sol[2] + a * a + b * b)


def test_is_a_hal_robot():
    r = _robot()
    assert isinstance(r, Robot)
    r.close()


def test_full_lock_circle_radius_at_wheelbase_midpoint():
    cfg = RobotConfig()
    r, ll = _robot(cfg), LowLevelController(cfg)
    _drive(r, ll, 0.5, cfg.geometry.max_steer, 3.0)  # reach speed and lock
    rec = []
    _drive(r, ll, 0.5, cfg.geometry.max_steer, 2 * math.pi * 1.29 / 0.5 + 0.5, rec)
    mid = np.array(
        [[s.pose.x + 0.425 * math.cos(s.pose.yaw), s.pose.y + 0.425 * math.sin(s.pose.yaw)] for s in rec]
    )
    yaw_turned = np.unwrap([s.pose.yaw for s in rec])
    assert yaw_turned[-1] - yaw_turned[0] > 2 * math.pi  # a full circle, counter-clockwise
    *_, radius = _fit_circle(mid)
    assert radius == pytest.approx(1.29, rel=0.05)
    r.close()


def test_straight_line_drifts_less_than_two_percent():
    cfg = RobotConfig()
    r, ll = _robot(cfg), LowLevelController(cfg)
    r.set_pose(Pose2(1.0, 2.0, 0.5))
    rec = []
    _drive(r, ll, 1.0, 0.0, 10.0, rec)
    start = Pose2(1.0, 2.0, 0.5)
    local = start.inverse_transform_points([[s.pose.x, s.pose.y] for s in rec])
    dist = local[-1, 0]
    assert dist > 8.0
    assert np.max(np.abs(local[:, 1])) < 0.02 * dist


def test_ackermann_wheel_angles_at_five_setpoints():
    cfg = RobotConfig()
    r, ll = _robot(cfg), LowLevelController(cfg)
    g = cfg.geometry
    for deg in (-35.0, -20.0, 5.0, 15.0, 30.0):
        _drive(r, ll, 0.3, math.radians(deg), 1.0)
        s = r.ground_truth()
        assert math.degrees(s.steer) == pytest.approx(deg, abs=0.5)
        left, right = ackermann_angles(s.steer, g.wheelbase, g.track)
        assert abs(math.degrees(s.wheel_angle_fl - left)) < 0.5
        assert abs(math.degrees(s.wheel_angle_fr - right)) < 0.5


def _trajectory_hash(seed=3, seconds=3.0):
    cfg = RobotConfig()
    r = _robot(cfg, seed=seed)
    rng = np.random.default_rng(99)
    h = hashlib.sha256()
    t = 0.0
    while t < seconds:
        t += 0.02
        r.sleep_until(t)
        f = r.read()
        h.update(np.asarray(r.data.qpos).tobytes())
        if f.imu is not None:
            h.update(np.asarray(f.imu.gyro + f.imu.accel).tobytes())
        if f.gnss is not None:
            h.update(np.asarray([f.gnss.lat, f.gnss.lon]).tobytes())
        h.update(str(f.drive.position_counts if f.drive else None).encode())
        r.send(
            ActuatorCommand(
                stamp=t, drive_value=float(rng.uniform(-10, 30)), steering_pwm=float(rng.uniform(-1, 1))
            )
        )
    return h.hexdigest()


def test_determinism_in_process_and_across_processes():
    a, b = _trajectory_hash(), _trajectory_hash()
    assert a == b
    assert _trajectory_hash(seed=4) != a  # sensor noise follows the seed
    code = "from tests.sim.test_backend import _trajectory_hash; print(_trajectory_hash())"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == a


def test_period_that_is_not_a_multiple_of_the_step_is_refused():
    cfg = validate(RobotConfig, {"sensors": {"imu": {"rate_hz": 300.0}}})
    with pytest.raises(ConfigError, match="imu"):
        _robot(cfg)
    with pytest.raises(ConfigError, match="multiple"):
        _robot(physics_dt=0.003)  # 100 Hz encoder: 10 ms is not a multiple of 3 ms


def test_read_returns_only_new_readings_at_their_rates():
    r = _robot()
    f0 = r.read()  # t = 0 samples
    assert f0.drive is not None and f0.imu is not None and f0.gnss is not None
    assert r.read().drive is None  # nothing new
    r.sleep_until(0.004)
    f = r.read()
    assert f.steering is not None and f.steering.stamp == pytest.approx(0.004) and f.drive is None
    r.sleep_until(0.2)
    f = r.read()
    assert (
        f.gnss.stamp == pytest.approx(0.2)
        and f.drive.stamp == pytest.approx(0.2)
        and f.imu.stamp == pytest.approx(0.2)
    )
    assert f.stamp == pytest.approx(0.2) and r.clock() == pytest.approx(0.2)
    assert not hasattr(f, "pose") and not hasattr(f, "truth")


def test_gnss_outage_and_encoder_counts():
    cfg = validate(RobotConfig, {"sensors": {"gnss": {"outages": [{"start": 0.5, "duration": 1.0}]}}})
    r = _robot(cfg)
    fixes = []
    counts = []
    for k in range(1, 101):
        r.send(ActuatorCommand(stamp=r.clock(), drive_value=20.0))
        r.sleep_until(k * 0.02)
        f = r.read()
        if f.gnss:
            fixes.append(f.gnss.stamp)
        if f.drive:
            counts.append(f.drive.position_counts)
    assert fixes and not any(0.5 <= t < 1.5 for t in fixes) and any(t >= 1.5 for t in fixes)
    assert counts[-1] > counts[0] and all(isinstance(c, int) for c in counts)
    s = r.ground_truth()
    motor_angle = 22.0 * r.data.qpos[r.model.joint("spr/diff").qposadr[0]]  # the encoder sits on the motor
    assert counts[-1] == math.floor(motor_angle / (2 * math.pi) * 16384)
    assert s.speed > 0.5


def test_drive_modes_and_estop():
    r = _robot()
    r.send(ActuatorCommand(stamp=0.0, drive_mode=DriveMode.DUTY, drive_value=0.1))
    r.sleep_until(3.0)
    v_duty = r.ground_truth().speed
    # no-load speed at 10 % duty: 0.1 * 5800 rpm / 22 * 2 pi r / 60 = 0.635 m/s, minus rolling losses
    assert 0.4 < v_duty < 0.64
    r.send(ActuatorCommand(stamp=3.0, drive_mode=DriveMode.RPM, drive_value=1500.0))
    r.sleep_until(6.0)
    assert r.ground_truth().speed == pytest.approx(1500.0 / 22 / 60 * 2 * math.pi * 0.23, rel=0.02)
    r.send(ActuatorCommand(stamp=6.0, drive_mode=DriveMode.BRAKE, drive_value=30.0))
    r.sleep_until(7.5)
    assert abs(r.ground_truth().speed) < 0.05
    r.send(ActuatorCommand(stamp=7.5, drive_value=40.0, steering_pwm=1.0, estop=True))
    r.sleep_until(8.5)
    s = r.ground_truth()
    assert abs(s.speed) < 0.05 and abs(s.steer) < 0.01  # relays open: no drive, no steering


def test_instability_raises_instead_of_hanging():
    r = _robot()
    r.data.qvel[0] = np.nan
    with pytest.raises(SimulationUnstable):
        r.sleep_until(0.1)


def test_substeps_accepts_whole_multiples_only():
    from sim.timing import substeps

    assert substeps(0.01, 0.002) == 5
    assert substeps(1 / 250, 0.002) == 2
    assert substeps(0.002, 0.002) == 1
    for bad in (0.003, 0.001, 1 / 300, 0.0):
        with pytest.raises(ConfigError):
            substeps(bad, 0.002)


def test_gnss_noise_bias_and_multipath_and_imu_bias():
    from mapping.geo import LocalProjection

    cfg = validate(
        RobotConfig,
        {
            "sensors": {
                "gnss": {
                    "rate_hz": 10.0,
                    "noise_std": 0.5,
                    "bias_std": 0.0,
                    "multipath_prob": 0.2,
                    "multipath_jump": 10.0,
                }
            }
        },
    )
    r = _robot(cfg, seed=2)
    proj = LocalProjection(45.5, -73.6)
    errs, gyro_z = [], []
    for k in range(1, 201):
        r.sleep_until(k * 0.1)
        f = r.read()
        truth = r.data.site_xpos[r.model.site("spr/gnss").id][:2]
        errs.append(np.linalg.norm(proj.to_local([[f.gnss.lon, f.gnss.lat]])[0] - truth))
        gyro_z.append(f.imu.gyro[2])
    errs = np.array(errs)
    jumps = errs > 5.0
    assert 0.1 < jumps.mean() < 0.3  # ~20 % of the fixes jump ~10 m
    small = errs[~jumps]
    assert 0.3 < np.sqrt(np.mean(small**2) / 2) < 0.7  # 1σ per axis ≈ 0.5 m
    imu = next(s.sensor for s in r._sched if s.sensor.field == "imu")
    # standing still: the gyro mean is the drawn constant bias
    assert np.mean(gyro_z) == pytest.approx(imu.gyro_bias[2], abs=3 * 0.002 / np.sqrt(200) + 1e-4)
