"""The proprioceptive sensors' noise models that a fitted noise profile sets: the drive odometry's scale
and wandering slip, the gyro bias's random walk, random GNSS outages."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robot.config import RobotConfig, validate
from robot.hal import ActuatorCommand
from sim.backend import SimRobot
from sim.world.robot_model import SCENE_XML_PATH


def _robot(sensors: dict, seed: int = 0) -> SimRobot:
    cfg = validate(RobotConfig, {"sensors": sensors})
    return SimRobot(SCENE_XML_PATH, cfg, np.random.default_rng(seed), origin=(45.5, -73.6))


def _motor_counts(r: SimRobot) -> float:
    return 22.0 * r.data.qpos[r.model.joint("spr/diff").qposadr[0]] / (2 * math.pi) * 16384


def _drive(r: SimRobot, seconds: float):
    counts, truth = [], []
    for k in range(1, int(seconds / 0.02) + 1):
        r.send(ActuatorCommand(stamp=r.clock(), drive_value=15.0))
        r.sleep_until(k * 0.02)
        f = r.read()
        if f.drive is not None:
            counts.append(f.drive.position_counts)
            truth.append(_motor_counts(r))
    return np.array(counts, float), np.array(truth)


def test_the_drive_odometry_reads_long_by_its_scale_and_wanders_with_its_slip():
    counts, truth = _drive(_robot({"encoders": {"speed_scale": 1.05}}), 4.0)
    moved = truth[-1] - truth[0]
    assert moved > 5e4
    assert (counts[-1] - counts[0]) / moved == pytest.approx(1.05, abs=1e-3)
    counts, truth = _drive(_robot({"encoders": {"slip_std": 0.05, "slip_tau": 0.5}}, seed=1), 4.0)
    ratio = np.diff(counts[::25]) / np.diff(truth[::25])  # over 0.25 s windows
    assert 0.01 < np.std(ratio) < 0.1 and np.mean(ratio) == pytest.approx(1.0, abs=0.05)
    counts, truth = _drive(_robot({}), 1.0)  # the default: the encoder reads the motor angle exactly
    assert np.all(counts == np.floor(truth))


def test_the_gyro_bias_walks():
    walk = 0.01  # [rad/s/sqrt(s)]
    r = _robot({"imu": {"gyro_noise_std": 0.0, "gyro_bias_walk": walk, "rate_hz": 100.0}}, seed=3)
    imu = next(s.sensor for s in r._sched if s.sensor.field == "imu")
    biases = []
    for k in range(1, 401):
        r.sleep_until(k * 0.05)
        r.read()
        biases.append(imu.gyro_bias.copy())
    steps = np.diff(np.array(biases), axis=0)  # 0.05 s apart
    assert np.std(steps) == pytest.approx(walk * math.sqrt(0.05), rel=0.15)


def test_random_gnss_outages_at_their_rate():
    r = _robot({"gnss": {"rate_hz": 5.0, "outage_rate_per_h": 360.0, "outage_mean_s": 2.0}}, seed=4)
    got = []
    for k in range(1, 601):
        r.sleep_until(k * 0.2)
        got.append(r.read().gnss is not None)
    missing = 1.0 - np.mean(got)
    # one outage every 10 s of 2 s on average: about 1/6 of the fixes missing
    assert 0.05 < missing < 0.35
    gaps = np.diff(np.flatnonzero(got))
    assert gaps.max() >= 5  # a second or more without a fix
