"""Gymnasium env ``spr/Patrol-v0``: the SPR on the HAL with its low-level loops, set-points as actions.

Action (float32, shape (2,)): [speed set-point [m/s], steering set-point [rad]], bounded by
``control.max_speed`` and ``geometry.max_steer``. Each ``step`` holds the action for ``action_period`` [s]
while :class:`robot.lowlevel.LowLevelController` runs the speed and steering loops on the
:class:`sim.backend.SimRobot` at their own rates.

Observation (Dict, float32 except ``encoder_counts`` float64; latest reading of each sensor, as the stack
would see it):

* ``motor_rpm`` (1,) drive-motor speed from the encoder [rev/min]; ``encoder_counts`` (1,) cumulative counts
* ``steering`` (1,) steering-encoder angle [rad]
* ``gyro`` (3,) [rad/s], ``accel`` (3,) [m/s²] in the IMU frame
* ``gnss_xy`` (2,) last GNSS fix in local ENU metres around ``origin``; ``gnss_age`` (1,) [s] since that fix
  (large before the first fix)
* ``setpoint`` (2,) the action in force
* with ``observe_cameras=True`` (off by default): ``camera_<name>`` (H, W, 3) uint8 for each enabled camera,
  from plug-in sensors built by ``sensors_factory(model, cfg, rng)``
  (e.g. ``sim.sensors.factory.make_sensors``)

Reward: distance [m] the robot travelled forward (along its heading) during the step, from ground truth.
Terminated when the chassis tilts beyond 45° (it rolled over); truncated after ``episode_seconds``.
``info`` carries the ground truth (``truth``: :class:`sim.backend.TruthState`) for scoring only.
``reset(seed=)`` seeds everything: the backend's sensor-noise Generator derives from the env's ``np_random``;
``options={"pose": Pose2}`` sets the start pose.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, ClassVar

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from mapping.geo import LocalProjection
from robot.config import ConfigError, RobotConfig
from robot.lowlevel import LowLevelController, run_loops_until
from sim.backend import SimRobot, load_model
from sim.world.robot_model import SCENE_XML_PATH

_BIG = 1.0e7
_NO_FIX_AGE = 1.0e6


def _box(n: int) -> spaces.Box:
    return spaces.Box(-_BIG, _BIG, shape=(n,), dtype=np.float32)


class PatrolEnv(gym.Env):
    """The SPR driven by (speed, steering) set-points; see the module docstring for the spaces."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}

    def __init__(
        self,
        cfg: RobotConfig | None = None,
        scene: Any = None,
        action_period: float = 0.1,
        episode_seconds: float = 60.0,
        origin: tuple[float, float] = (0.0, 0.0),
        physics_dt: float = 0.002,
        observe_cameras: bool = False,
        sensors_factory: Callable[[mujoco.MjModel, RobotConfig, np.random.Generator], list] | None = None,
    ) -> None:
        self.cfg = cfg or RobotConfig()
        self.model = load_model(SCENE_XML_PATH if scene is None else scene)
        self.action_period = float(action_period)
        self.episode_seconds = float(episode_seconds)
        self.origin = origin
        self.physics_dt = physics_dt
        self.observe_cameras = observe_cameras
        self.sensors_factory = sensors_factory
        if observe_cameras and sensors_factory is None:
            raise ConfigError(
                "PatrolEnv: observe_cameras=True needs a sensors_factory that builds the cameras"
            )
        c = self.cfg
        hi = np.array([c.control.max_speed, c.geometry.max_steer], dtype=np.float32)
        self.action_space = spaces.Box(-hi, hi, dtype=np.float32)
        obs = {
            "motor_rpm": _box(1),
            "encoder_counts": spaces.Box(-1e15, 1e15, shape=(1,), dtype=np.float64),
            "steering": _box(1),
            "gyro": _box(3),
            "accel": _box(3),
            "gnss_xy": _box(2),
            "gnss_age": spaces.Box(0.0, _BIG, shape=(1,), dtype=np.float32),
            "setpoint": spaces.Box(-hi, hi, dtype=np.float32),
        }
        self._cam_names = [cam.name for cam in c.sensors.cameras if cam.enabled] if observe_cameras else []
        for cam in c.sensors.cameras:
            if cam.name in self._cam_names:
                obs[f"camera_{cam.name}"] = spaces.Box(
                    0, 255, shape=(cam.height, cam.width, 3), dtype=np.uint8
                )
        self.observation_space = spaces.Dict(obs)
        self.robot: SimRobot | None = None
        self.controller = LowLevelController(c)
        self._obs: dict[str, np.ndarray] = {}
        self._gnss_stamp: float | None = None
        self._projection = LocalProjection(float(origin[0]), float(origin[1]))

    # ------------------------------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if self.robot is not None:
            self.robot.close()
        rng = np.random.default_rng(int(self.np_random.integers(0, 2**63 - 1)))
        sensor_rng, robot_rng = rng.spawn(2)
        sensors = self.sensors_factory(self.model, self.cfg, sensor_rng) if self.sensors_factory else []
        self.robot = SimRobot(self.model, self.cfg, robot_rng, self.origin, self.physics_dt, sensors)
        if options and options.get("pose") is not None:
            self.robot.set_pose(options["pose"])
        self.controller.reset()
        self._gnss_stamp = None
        self._obs = {k: np.zeros(s.shape, dtype=s.dtype) for k, s in self.observation_space.spaces.items()}
        self._obs["gnss_age"][0] = _NO_FIX_AGE
        frame = self.robot.read()
        self._absorb(frame, np.zeros(2, dtype=np.float32))
        self.robot.send(self.controller.update(frame, 0.0, 0.0, self.robot.clock()))
        return self._observation(), {"truth": self.robot.ground_truth()}

    def step(self, action):
        if self.robot is None:
            raise RuntimeError("call reset() before step()")
        a = np.clip(
            np.asarray(action, dtype=np.float32).reshape(2), self.action_space.low, self.action_space.high
        )
        r, ll = self.robot, self.controller
        before = r.ground_truth()
        t_end = r.clock() + self.action_period
        run_loops_until(r, ll, t_end, float(a[0]), float(a[1]), on_frame=lambda f: self._absorb(f, a))
        r.sleep_until(t_end)
        self._absorb(r.read(), a)
        after = r.ground_truth()
        reward = (after.pose.x - before.pose.x) * math.cos(before.pose.yaw) + (
            after.pose.y - before.pose.y
        ) * math.sin(before.pose.yaw)
        terminated = bool(self._tilt() > math.radians(45.0))
        truncated = bool(r.clock() >= self.episode_seconds - 1e-9)
        return self._observation(), float(reward), terminated, truncated, {"truth": after}

    def close(self) -> None:
        if self.robot is not None:
            self.robot.close()
            self.robot = None

    # ------------------------------------------------------------------------------------------ internals
    def _tilt(self) -> float:
        return self.robot.tilt()

    def _absorb(self, frame, setpoint) -> None:
        o = self._obs
        if frame.drive is not None:
            o["motor_rpm"][0] = frame.drive.rpm
            o["encoder_counts"][0] = frame.drive.position_counts
        if frame.steering is not None:
            o["steering"][0] = frame.steering.angle
        if frame.imu is not None:
            o["gyro"][:] = frame.imu.gyro
            o["accel"][:] = frame.imu.accel
        if frame.gnss is not None:
            xy = self._projection.to_local([[frame.gnss.lon, frame.gnss.lat]])[0]
            o["gnss_xy"][:] = xy
            self._gnss_stamp = frame.gnss.stamp
        for cam in frame.cameras:
            key = f"camera_{cam.name}"
            if key in o:
                o[key][:] = cam.image
        o["setpoint"][:] = setpoint
        if self._gnss_stamp is not None:
            o["gnss_age"][0] = frame.stamp - self._gnss_stamp

    def _observation(self) -> dict[str, np.ndarray]:
        return {k: v.copy() for k, v in self._obs.items()}


def make_env(**kwargs) -> PatrolEnv:
    """Entry point of ``spr/Patrol-v0`` (keyword arguments as :class:`PatrolEnv`)."""
    return PatrolEnv(**kwargs)
