import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import sim  # noqa: F401  (registers spr/Patrol-v0)
from perception.geometry import Pose2
from robot.config import ConfigError, RobotConfig
from robot.hal import CameraImage
from sim.env import SETTLE_S, PatrolEnv


def _tiny_lot_kwargs():
    """The generated-lot configuration of docs/gymnasium.md (the tiny lot, its robot, cameras on)."""
    from sim.scenario import load_scenario, resolve_path
    from sim.world.build import build_world

    sc = load_scenario(resolve_path("tiny"))
    _lot, _, spec = build_world(sc)
    return {
        "cfg": sc.robot,
        "scene": spec.compile(),
        "origin": (sc.origin.lat, sc.origin.lon),
        "observe_cameras": True,
        "render_mode": "rgb_array",
    }


@pytest.mark.parametrize(
    "kwargs",
    [{}, {"observe_cameras": True}, {"render_mode": "rgb_array"}, "tiny lot"],
    ids=["set-points", "cameras", "rgb_array", "tiny-lot"],
)
def test_every_documented_configuration_passes_check_env(kwargs):
    kwargs = _tiny_lot_kwargs() if kwargs == "tiny lot" else kwargs
    env = gym.make("spr/Patrol-v0", **kwargs)
    check_env(env.unwrapped)  # the render check included: it makes the env in every listed render mode
    env.close()


def test_rgb_array_renders_the_robot_from_behind():
    env = gym.make("spr/Patrol-v0", render_mode="rgb_array", render_width=320, render_height=240)
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (240, 320, 3) and frame.dtype == np.uint8
    # the white chassis (lit top, shaded back) stands in the middle of the picture, on the grey floor
    light = frame.min(axis=2) > 150
    ys, xs = np.nonzero(light)
    assert 0.005 < light.mean() < 0.1
    assert 0.4 * 320 < xs.mean() < 0.6 * 320 and 0.25 * 240 < ys.mean() < 0.65 * 240
    before = frame.copy()
    for _ in range(10):
        env.step(np.array([2.0, 0.0], dtype=np.float32))
    assert not np.array_equal(env.render(), before)  # the floor moved under the following camera
    env.close()


def test_render_modes_are_checked_at_construction(monkeypatch):
    with pytest.raises(ConfigError, match="render_mode 'top'"):
        PatrolEnv(render_mode="top")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(ConfigError, match="needs a display"):
        PatrolEnv(render_mode="human")
    assert PatrolEnv().render() is None  # no render mode: nothing to draw


def test_the_first_observation_is_of_a_robot_at_rest():
    env = PatrolEnv()
    obs, info = env.reset(seed=0)
    assert obs["accel"][2] == pytest.approx(9.81, abs=0.2)  # gravity from the first observation on
    assert np.abs(obs["gyro"]).max() < 0.05 and abs(obs["motor_rpm"][0]) < 1.0
    assert info["truth"].speed == pytest.approx(0.0, abs=1e-3)
    env.close()


def test_cameras_work_at_the_default_physics_step():
    env = PatrolEnv(observe_cameras=True, episode_seconds=0.5)
    obs, _ = env.reset(seed=0)
    cams = [c for c in env.cfg.sensors.cameras if c.enabled]
    assert cams and all(obs[f"camera_{c.name}"].shape == (c.height, c.width, 3) for c in cams)
    assert all(obs[f"camera_{c.name}"].std() > 5 for c in cams)  # rendered, not blank
    trunc = False
    while not trunc:
        obs, _r, _term, trunc, info = env.step(np.zeros(2, dtype=np.float32))
    assert info["truth"].stamp == pytest.approx(0.6)  # settle (0.1 s) + the episode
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
    assert not term and info["truth"].stamp == pytest.approx(SETTLE_S + 2.0)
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
