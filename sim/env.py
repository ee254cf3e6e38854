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
* with ``observe_cameras=True`` (off by default): ``camera_<name>`` (H, W, 3) uint8 for each enabled camera
  of ``cfg``, rendered as :mod:`sim.sensors.camera` renders them (the LiDAR and LRF are not simulated, so
  any ``physics_dt`` that divides the camera periods works); ``sensors_factory(model, cfg, rng)`` replaces
  the cameras with other plug-in sensors (:class:`sim.sensors.base.SimSensor`)

Reward: distance [m] the robot travelled forward (along its heading) during the step, from ground truth.
Terminated when the chassis tilts beyond 45° (it rolled over); truncated after ``episode_seconds`` of the
episode. ``info`` carries the ground truth (``truth``: :class:`sim.backend.TruthState`) for scoring only.
``reset(seed=)`` seeds everything: the backend's sensor-noise Generator derives from the env's ``np_random``;
``options={"pose": Pose2}`` sets the start pose. The robot is placed a hair above the ground, so ``reset``
lets it settle on its wheels for ``SETTLE_S`` (set-points zero) before the first observation: the IMU then
reads gravity, as a robot standing still does; the episode's clock starts there.

Rendering (``render_mode``): ``"rgb_array"`` returns a (``render_height``, ``render_width``, 3) uint8 view
from a camera that follows the robot from behind and above (headless, as everything here);
``"human"`` shows the same scene in MuJoCo's viewer window, where a display exists (``DISPLAY`` or
``WAYLAND_DISPLAY``), updated every step.
"""

from __future__ import annotations

import math
import os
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
SETTLE_S = 0.1  # [s] the robot comes to rest on its wheels (IMU within 0.01 m/s² of g) before an episode
RENDER_MODES = ("rgb_array", "human")


def _box(n: int) -> spaces.Box:
    return spaces.Box(-_BIG, _BIG, shape=(n,), dtype=np.float32)


def camera_sensors(model: mujoco.MjModel, cfg: RobotConfig, rng: np.random.Generator) -> list:
    """The enabled cameras of ``cfg`` alone (:func:`sim.sensors.factory.make_sensors` without the LiDAR
    and the LRF, with the same noise streams for the cameras)."""
    from sim.sensors.factory import make_sensors

    s = cfg.sensors
    cams_only = s.model_copy(
        update={
            "lidar": s.lidar.model_copy(update={"enabled": False}),
            "lrf": s.lrf.model_copy(update={"enabled": False}),
        }
    )
    return make_sensors(model, cfg.model_copy(update={"sensors": cams_only}), rng)


def has_display() -> bool:
    """Whether a window can be opened (an X11 or Wayland display)."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


class PatrolEnv(gym.Env):
    """The SPR driven by (speed, steering) set-points; see the module docstring for the spaces."""

    # "human" only where a window can open (Gymnasium's checker tries every mode listed)
    metadata: ClassVar[dict[str, Any]] = {
        "render_modes": ["rgb_array", "human"] if has_display() else ["rgb_array"],
        "render_fps": 10,
    }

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
        render_mode: str | None = None,
        render_width: int = 640,
        render_height: int = 480,
    ) -> None:
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise ConfigError(
                f"PatrolEnv: render_mode {render_mode!r} is not one of {', '.join(RENDER_MODES)}"
            )
        if render_mode == "human" and not has_display():
            raise ConfigError(
                "PatrolEnv: render_mode 'human' needs a display (DISPLAY or WAYLAND_DISPLAY); "
                "use 'rgb_array' headless"
            )
        self.cfg = cfg or RobotConfig()
        self.model = load_model(SCENE_XML_PATH if scene is None else scene)
        self.action_period = float(action_period)
        self.episode_seconds = float(episode_seconds)
        self.origin = origin
        self.physics_dt = physics_dt
        self.observe_cameras = observe_cameras
        if sensors_factory is None and observe_cameras:
            sensors_factory = camera_sensors
        self.sensors_factory = sensors_factory
        self.render_mode = render_mode
        self.render_size = (int(render_height), int(render_width))
        self.metadata = {**self.metadata, "render_fps": max(1, round(1.0 / self.action_period))}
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
        self._t0 = 0.0
        self._projection = LocalProjection(float(origin[0]), float(origin[1]))
        self._renderer: mujoco.Renderer | None = None
        self._viewer = None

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
        zero = np.zeros(2, dtype=np.float32)
        r = self.robot
        run_loops_until(r, self.controller, SETTLE_S, 0.0, 0.0, on_frame=lambda f: self._absorb(f, zero))
        r.sleep_until(SETTLE_S)
        self._absorb(r.read(), zero)
        self._t0 = r.clock()
        if self._viewer is not None:  # the viewer shows one MjData: the new episode's
            self._viewer.close()
            self._viewer = None
        if self.render_mode == "human":
            self.render()
        return self._observation(), {"truth": r.ground_truth()}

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
        truncated = bool(r.clock() - self._t0 >= self.episode_seconds - 1e-9)
        if self.render_mode == "human":
            self.render()
        return self._observation(), float(reward), terminated, truncated, {"truth": after}

    def render(self):
        """``rgb_array``: the chase view as an (H, W, 3) uint8 array; ``human``: the viewer window is
        brought up to date (returns None); no render mode: None."""
        if self.render_mode is None or self.robot is None:
            return None
        if self.render_mode == "human":
            return self._render_human()
        if self._renderer is None:
            h, w = self.render_size
            vis = self.model.vis.global_
            vis.offheight, vis.offwidth = max(vis.offheight, h), max(vis.offwidth, w)
            self._renderer = mujoco.Renderer(self.model, height=h, width=w)
        self._renderer.update_scene(self.robot.data, camera=self._chase_camera())
        return self._renderer.render().copy()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self._viewer is not None:
            self._viewer.close()
            self._viewer = None
        if self.robot is not None:
            self.robot.close()
            self.robot = None

    # ------------------------------------------------------------------------------------------ internals
    def _chase_camera(self) -> mujoco.MjvCamera:
        """Behind and above the chassis, looking along its heading."""
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
        cam.trackbodyid = self.model.body("spr/chassis").id
        cam.distance = 6.0
        cam.elevation = -25.0
        cam.azimuth = math.degrees(self.robot.ground_truth().pose.yaw) + 180.0
        return cam

    def _render_human(self) -> None:
        if self._viewer is None:
            import mujoco.viewer

            self._viewer = mujoco.viewer.launch_passive(self.model, self.robot.data)
            chase = self._chase_camera()
            with self._viewer.lock():
                v = self._viewer.cam
                v.type, v.trackbodyid = chase.type, chase.trackbodyid
                v.distance, v.elevation, v.azimuth = chase.distance, chase.elevation, chase.azimuth
        self._viewer.sync()
        return None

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
