"""The sim backend of the HAL: :class:`SimRobot` implements :class:`robot.hal.Robot` on MuJoCo.

Time is the physics step count × ``physics_dt``. Every sensor (the proprioceptive ones of
``sim/sensors/proprio.py`` and the plug-ins of ``sim/sensors``) has a period that must be a whole multiple of
the physics step (:func:`sim.timing.substeps`); it is sampled at t = 0, period, 2·period, ... and its latest
reading waits in a buffer until :meth:`SimRobot.read`. :meth:`sleep_until` steps physics with ``mj_step`` in
chunks that end at the next sensor due time (and at most ``MAX_DRIVE_CHUNK`` steps, the rate at which the
simulated VESC recomputes its current).

The motor controller (VESC) is modelled here, between ``ActuatorCommand`` and the MuJoCo actuator
``spr/drive`` whose ctrl is the phase current [A]:

* ``CURRENT``: the commanded current, clamped to ±``max_current_a``;
* ``DUTY``: I = (V·duty − Ke·ω_m)/R (a duty-driven DC motor);
* ``BRAKE``: I = −I_brake · clip(ω_m/ω_ε, −1, 1) (regenerative brake, fading to zero at standstill);
* ``RPM``: the VESC's *own* speed loop (a PI on motor rpm at the chunk rate) — an option the real VESC
  offers; the stack's own loop is :class:`robot.lowlevel.LowLevelController` in CURRENT mode.

In every mode the current is then limited by the supply voltage: (−V − Ke·ω_m)/R ≤ I ≤ (V − Ke·ω_m)/R,
with Ke = V/ω_noload, which gives the back-EMF fall-off of torque near no-load speed. E-stop (the
normally-closed relays) sets the drive current and the steering PWM to zero while it is asserted.

Readings from MuJoCo's sensors and site poses are those computed at the start of the last physics step
(≤ one step old, as ``mj_step`` leaves them); encoder angles use the current ``qpos``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from perception.geometry import Pose2
from robot.config import RobotConfig
from robot.hal import ActuatorCommand, DriveMode, SensorFrame
from sim.sensors.proprio import DriveEncoderSim, DriveTelemetry, GnssSim, ImuSim, SteeringEncoderSim
from sim.streams import install_mujoco_hook
from sim.timing import substeps

install_mujoco_hook()

MAX_DRIVE_CHUNK = 0.01
"""[s] the simulated VESC recomputes its current at least this often."""
BRAKE_FADE_SPEED = 0.2
"""[m/s] below this ground speed equivalent the regenerative brake current fades linearly to zero."""
VESC_RPM_KP = 0.02
"""[A/rpm] proportional gain of the VESC's own speed loop (RPM mode)."""
VESC_RPM_KI = 0.2
"""[A/(rpm s)] integral gain of the VESC's own speed loop (RPM mode)."""
_WARN_BADQACC = int(mujoco.mjtWarning.mjWARN_BADQACC)
_WARN_BADQVEL = int(mujoco.mjtWarning.mjWARN_BADQVEL)
_WARN_BADQPOS = int(mujoco.mjtWarning.mjWARN_BADQPOS)


class SimulationUnstable(RuntimeError):
    """Physics diverged (NaN/Inf state or MuJoCo's bad-acceleration reset)."""


@dataclass(frozen=True)
class TruthState:
    """Ground truth for scoring only (never in a SensorFrame).

    stamp [s]; pose of base_link in map (x, y [m], yaw [rad]); forward and lateral speed of base_link
    [m/s] in base_link; yaw rate [rad/s]; virtual steering angle, left and right front wheel (knuckle)
    angles [rad]; left and right rear wheel speeds [rad/s]; height z [m] of base_link.
    """

    stamp: float
    pose: Pose2
    speed: float
    lateral_speed: float
    yaw_rate: float
    steer: float
    wheel_angle_fl: float
    wheel_angle_fr: float
    wheel_speed_rl: float
    wheel_speed_rr: float
    z: float


def load_model(model_or_xml: Any) -> mujoco.MjModel:
    """MjModel from an MjModel, an MjSpec, a path to an MJCF file, or MJCF text."""
    if isinstance(model_or_xml, mujoco.MjModel):
        return model_or_xml
    if isinstance(model_or_xml, mujoco.MjSpec):
        return model_or_xml.compile()
    if isinstance(model_or_xml, Path) or (
        isinstance(model_or_xml, str) and not model_or_xml.lstrip().startswith("<")
    ):
        return mujoco.MjModel.from_xml_path(str(model_or_xml))
    if isinstance(model_or_xml, str):
        return mujoco.MjModel.from_xml_string(model_or_xml)
    raise TypeError(f"cannot make an MjModel from {type(model_or_xml).__name__}")


class _Scheduled:
    __slots__ = ("due", "every", "sensor")

    def __init__(self, sensor, every: int):
        self.sensor = sensor
        self.every = every
        self.due = 0


class SimRobot:
    """MuJoCo robot behind the HAL. ``origin`` = WGS84 (lat, lon) [deg] of the map frame's origin.

    ``model_or_xml`` must contain the SPR (``spr/...`` names). The model's timestep is set to
    ``physics_dt`` [s] and its integrator to implicitfast. ``sensors`` are plug-ins following
    :class:`sim.sensors.base.SimSensor`; they are closed by :meth:`close`.
    """

    def __init__(
        self,
        model_or_xml: Any,
        cfg: RobotConfig,
        rng: np.random.Generator,
        origin: tuple[float, float] = (0.0, 0.0),
        physics_dt: float = 0.002,
        sensors: Sequence[Any] = (),
    ) -> None:
        self.cfg = cfg
        self.model = load_model(model_or_xml)
        self.model.opt.timestep = physics_dt
        self.model.opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
        self.data = mujoco.MjData(self.model)
        # views into the data checked after every physics chunk (a field read through the bindings costs
        # several µs each time)
        self._warnings = self.data.warning.number
        self._qpos = self.data.qpos
        self.physics_dt = float(physics_dt)
        self.origin = (float(origin[0]), float(origin[1]))
        m = self.model
        self._root_q = int(m.joint("spr/root").qposadr[0])
        self._root_v = int(m.joint("spr/root").dofadr[0])
        self._q = {
            n: int(m.joint(f"spr/{n}").qposadr[0])
            for n in ("steer", "knuckle_fl", "knuckle_fr", "wheel_rl", "wheel_rr")
        }
        self._v = {n: int(m.joint(f"spr/{n}").dofadr[0]) for n in ("steer", "wheel_rl", "wheel_rr", "diff")}
        self._act_drive = int(m.actuator("spr/drive").id)
        self._act_steer = int(m.actuator("spr/steer_motor").id)
        self._chassis = int(m.body("spr/chassis").id)

        d = cfg.drive
        self._v_bat = d.battery_voltage
        self._i_max = d.max_current_a
        self._ke = d.battery_voltage / (d.max_motor_rpm * 2.0 * math.pi / 60.0)
        self._r = d.phase_resistance
        self._brake_eps = BRAKE_FADE_SPEED / cfg.geometry.tire_radius * d.gear_ratio  # motor [rad/s]
        self._rpm_int = 0.0
        self.telemetry = DriveTelemetry(voltage_v=d.battery_voltage)

        rngs = rng.spawn(4)
        self.drive_encoder = DriveEncoderSim(m, cfg, rngs[0], self.telemetry)
        proprio: list[Any] = [self.drive_encoder, SteeringEncoderSim(m, cfg, rngs[1])]
        if cfg.sensors.imu.enabled:
            proprio.append(ImuSim(m, cfg, rngs[2]))
        if cfg.sensors.gnss.enabled:
            proprio.append(GnssSim(m, cfg, rngs[3], self.origin))
        self._plugins = list(sensors)
        self._sched = []
        for s in proprio + self._plugins:
            self._sched.append(_Scheduled(s, substeps(s.period, physics_dt, f"sensor '{s.name}' period")))
        self._max_chunk = max(1, int(math.floor(MAX_DRIVE_CHUNK / physics_dt + 1e-9)))

        self._step = 0
        self._cmd = ActuatorCommand(stamp=0.0)
        self._pending: dict[str, Any] = {}
        self._cams: list[Any] = []
        self._closed = False
        mujoco.mj_forward(m, self.data)
        self.drive_encoder.reset(self.data)
        self._sample_due()

    # ------------------------------------------------------------------------------------------ HAL
    def clock(self) -> float:
        """Sim time [s]."""
        return self._step * self.physics_dt

    def read(self) -> SensorFrame:
        """The latest reading of each sensor sampled since the previous call (all camera images)."""
        p, self._pending = self._pending, {}
        cams, self._cams = tuple(self._cams), []
        return SensorFrame(stamp=self.clock(), cameras=cams, **p)

    def send(self, cmd: ActuatorCommand) -> None:
        """Hold ``cmd`` until the next send (drive mode/value, steering PWM, e-stop)."""
        if cmd.drive_mode != self._cmd.drive_mode:
            self._rpm_int = 0.0
        self._cmd = cmd

    def sleep_until(self, t: float) -> None:
        """Step physics until sim time reaches ``t`` [s] (rounded up to a whole physics step)."""
        if self._closed:
            raise RuntimeError("SimRobot is closed")
        target = int(math.ceil(t / self.physics_dt - 1e-9))
        m, d = self.model, self.data
        while self._step < target:
            nxt = min(s.due for s in self._sched)
            n = min(target, nxt, self._step + self._max_chunk) - self._step
            self._apply_command()
            mujoco.mj_step(m, d, nstep=n)
            self._step += n
            self._check_stable()
            self._sample_due()

    def close(self) -> None:
        if not self._closed:
            for s in self._plugins:
                s.close()
            self._closed = True

    # ------------------------------------------------------------------------------------------ truth
    def ground_truth(self) -> TruthState:
        """True state now, for scoring; never part of a SensorFrame."""
        d = self.data
        q, v = d.qpos, d.qvel
        a, b = self._root_q, self._root_v
        w, x, y, z = q[a + 3 : a + 7]
        yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        rot = np.empty(9)
        mujoco.mju_quat2Mat(rot, q[a + 3 : a + 7])
        rot = rot.reshape(3, 3)
        v_body = rot.T @ v[b : b + 3]
        yaw_rate = float((rot @ v[b + 3 : b + 6])[2])
        return TruthState(
            stamp=self.clock(),
            pose=Pose2(float(q[a]), float(q[a + 1]), yaw),
            speed=float(v_body[0]),
            lateral_speed=float(v_body[1]),
            yaw_rate=yaw_rate,
            steer=float(q[self._q["steer"]]),
            wheel_angle_fl=float(q[self._q["knuckle_fl"]]),
            wheel_angle_fr=float(q[self._q["knuckle_fr"]]),
            wheel_speed_rl=float(v[self._v["wheel_rl"]]),
            wheel_speed_rr=float(v[self._v["wheel_rr"]]),
            z=float(q[a + 2]),
        )

    def tilt(self) -> float:
        """Angle [rad] between the chassis z axis and the world vertical (ground truth)."""
        r = np.empty(9)
        mujoco.mju_quat2Mat(r, self.data.qpos[self._root_q + 3 : self._root_q + 7])
        return math.acos(min(1.0, max(-1.0, float(r[8]))))

    def label_images(self) -> dict[str, Any]:
        """Ground-truth label images (:class:`sim.sensors.labels.LabelImage`) of every camera plug-in at
        the current state, by camera name. For scoring and datasets only; never part of a SensorFrame."""
        return {
            s.name: s.label_image(self.model, self.data, self.clock())
            for s in self._plugins
            if hasattr(s, "label_image")
        }

    def camera_images(self) -> dict[str, Any]:
        """Render every camera plug-in now (outside the sensor schedule): for start views and datasets."""
        return {
            s.name: s.sample(self.model, self.data, self.clock())
            for s in self._plugins
            if s.field == "cameras"
        }

    def set_pose(self, pose: Pose2) -> None:
        """Place base_link at ``pose`` on the ground, at rest (velocities zeroed, steering kept)."""
        d = self.data
        a = self._root_q
        d.qpos[a : a + 3] = (pose.x, pose.y, d.qpos[a + 2])
        d.qpos[a + 3 : a + 7] = (math.cos(pose.yaw / 2.0), 0.0, 0.0, math.sin(pose.yaw / 2.0))
        d.qvel[:] = 0.0
        d.qacc_warmstart[:] = 0.0
        mujoco.mj_forward(self.model, d)
        self.drive_encoder.reset(d)

    # ------------------------------------------------------------------------------------------ internals
    def motor_speed(self) -> float:
        """Drive motor shaft speed [rad/s] = gear ratio × carrier speed."""
        return self.cfg.drive.gear_ratio * float(self.data.qvel[self._v["diff"]])

    def _drive_current(self) -> float:
        cmd = self._cmd
        if cmd.estop:
            return 0.0
        w = self.motor_speed()
        val = float(cmd.drive_value)
        if not math.isfinite(val):
            val = 0.0
        if cmd.drive_mode is DriveMode.CURRENT:
            i = val
        elif cmd.drive_mode is DriveMode.DUTY:
            i = (self._v_bat * min(max(val, -1.0), 1.0) - self._ke * w) / self._r
        elif cmd.drive_mode is DriveMode.BRAKE:
            i = -min(max(val, 0.0), self._i_max) * min(max(w / self._brake_eps, -1.0), 1.0)
        elif cmd.drive_mode is DriveMode.RPM:
            err = val - w * 60.0 / (2.0 * math.pi)
            dt = self._max_chunk * self.physics_dt
            p = VESC_RPM_KP * err
            self._rpm_int = min(max(self._rpm_int + VESC_RPM_KI * err * dt, -self._i_max), self._i_max)
            i = p + self._rpm_int
        else:  # pragma: no cover - enum is closed
            raise ValueError(f"unknown drive mode {cmd.drive_mode}")
        hi = min(self._i_max, (self._v_bat - self._ke * w) / self._r)
        lo = max(-self._i_max, (-self._v_bat - self._ke * w) / self._r)
        return min(max(i, lo), hi) if lo <= hi else 0.0

    def _apply_command(self) -> None:
        i = self._drive_current()
        self.telemetry.current_a = i
        self.data.ctrl[self._act_drive] = i
        pwm = 0.0 if self._cmd.estop else float(self._cmd.steering_pwm)
        self.data.ctrl[self._act_steer] = min(max(pwm, -1.0), 1.0) if math.isfinite(pwm) else 0.0

    def _check_stable(self) -> None:
        n = self._warnings
        bad = n[_WARN_BADQACC] + n[_WARN_BADQVEL] + n[_WARN_BADQPOS]
        if bad > 0 or not np.isfinite(self._qpos).all():
            raise SimulationUnstable(
                f"physics diverged at t={self.clock():.3f} s (bad qacc / non-finite state); "
                f"check physics_dt={self.physics_dt} and the model"
            )

    def _sample_due(self) -> None:
        k = self._step
        stamp = self.clock()
        for s in self._sched:
            if s.due <= k:
                s.due += s.every
                reading = s.sensor.sample(self.model, self.data, stamp)
                if reading is None:
                    continue
                if s.sensor.field == "cameras":
                    self._cams.append(reading)
                else:
                    self._pending[s.sensor.field] = reading
