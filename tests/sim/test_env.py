import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import sim  # noqa: F401  (registers spr/Patrol-v0)
from perception.geometry import Pose2
from robot.config import ConfigError, RobotConfig
from robot.hal import CameraImage
from sim.env import PatrolEnv


def test_registered_and_check_env_passes():
    env = gym.make("spr/Patrol-v0", action_period=0.05)
    check_env(env.unwrapped, skip_render_check=True)
    env.close()


def _rollout(seed, n=15):
    env = PatrolEnv(action_period=0.1)
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for k in range(n):
        obs, _reward, _term, _trunc, info = env.step(np.array([1.0, 0.3 * math.sin(k / 3)], dtype=np.float32))
        out.append(obs)
    env.close()
    return out, info["truth"]


def test_reset_seed_makes_rollouts_identical_and_seeds_the_noise():
    a, ta = _rollout(5)
    b, tb = _rollout(5)
    c, _ = _rollout(6)
    for oa, ob in zip(a, b):
        for k in oa:
            np.testing.assert_array_equal(oa[k], ob[k])
    assert ta == tb
    assert not np.array_equal(a[-1]["gyro"], c[-1]["gyro"])  # different seed, different IMU noise


def test_driving_forward_rewards_distance_and_observes_sensors():
    env = PatrolEnv(action_period=0.1, episode_seconds=2.0)
    obs, info = env.reset(seed=0, options={"pose": Pose2(3.0, -2.0, math.pi / 2)})
    assert info["truth"].pose.x == pytest.approx(3.0)
    total, trunc = 0.0, False
    while not trunc:
        obs, reward, term, trunc, info = env.step(np.array([1.0, 0.0], dtype=np.float32))
        total += reward
    assert not term and info["truth"].stamp == pytest.approx(2.0)
    assert total == pytest.approx(info["truth"].pose.y + 2.0, abs=1e-3) and total > 1.2
    v = obs["motor_rpm"][0] / 22.0 * 2 * math.pi * 0.23 / 60.0
    assert v == pytest.approx(1.0, abs=0.05)
    assert abs(obs["gnss_xy"][0] - 3.0) < 5.0 and obs["gnss_age"][0] < 0.21
    assert obs["accel"][2] == pytest.approx(9.81, abs=0.5)


class _FakeCamera:
    """A plug-in camera (SimSensor shape) that returns a constant image; stands in for sim.sensors.camera."""

    field = "cameras"

    def __init__(self, cam_cfg):
        self.name = cam_cfg.name
        self.period = 1.0 / cam_cfg.rate_hz
        self.cfg = cam_cfg
        self.closed = False

    def sample(self, model, data, stamp):
        img = np.full((self.cfg.height, self.cfg.width, 3), 7, dtype=np.uint8)
        return CameraImage(stamp, self.name, img, self.cfg.intrinsics(), self.cfg.mount.to_mount())

    def close(self):
        self.closed = True


def test_camera_observations_are_optional_and_come_from_plug_in_sensors():
    assert not any(k.startswith("camera_") for k in PatrolEnv().observation_space.spaces)
    with pytest.raises(ConfigError):
        PatrolEnv(observe_cameras=True)
    made = []

    def factory(model, cfg, rng):
        made.extend(_FakeCamera(c) for c in cfg.sensors.cameras)
        return list(made)

    env = PatrolEnv(observe_cameras=True, sensors_factory=factory, action_period=0.1)
    obs, _ = env.reset(seed=0)
    obs, *_ = env.step(np.zeros(2, dtype=np.float32))
    cam = RobotConfig().sensors.cameras[0]
    assert obs[f"camera_{cam.name}"].shape == (cam.height, cam.width, 3)
    assert obs[f"camera_{cam.name}"].max() == 7
    env.close()
    assert made and made[0].closed
