"""Proprioceptive sensors of the SPR, simulated with the real parts' characteristics.

Each sensor follows the :class:`sim.sensors.base.SimSensor` shape (``name``, ``field``, ``period``,
``sample(model, data, stamp)``, ``close()``) so the backend schedules them like the plug-ins; each owns
its own ``numpy.random.Generator`` (spawned from the backend's). ``sample`` may return ``None`` (no reading,
e.g. during a GNSS outage).

* :class:`DriveEncoderSim` — AS5047P on the BLDC shaft: motor angle = gear_ratio × the differential carrier's
  angle (joint ``spr/diff``, the mean of the two rear wheel angles); cumulative signed counts
  (``floor``, 14-bit = 16384 per rev), rpm from the count difference over the encoder period as the VESC
  reports it; the phase current the backend applied. As odometry it errs as real wheels do beyond the
  model's own slip: by a scale (``encoders.speed_scale``: the tyre's rolling radius is not the nominal
  one) and a scale error that wanders (a first-order Gauss–Markov process, ``slip_std``, ``slip_tau``).
* :class:`SteeringEncoderSim` — absolute encoder on the virtual steering axis, quantised to ``encoder_bits``
  over one turn.
* :class:`ImuSim` — MuJoCo gyro/accelerometer at site ``spr/imu`` + a bias drawn at start that random-walks
  (``gyro_bias_walk``) + white noise.
* :class:`GnssSim` — position of site ``spr/gnss`` → lat/lon through ``mapping.geo.LocalProjection``; white
  noise + a first-order Gauss–Markov bias (σ_b, τ) + optional multipath jumps; no fix during outages, the
  scheduled ones and random ones (Poisson starts at ``outage_rate_per_h``, exponential durations of mean
  ``outage_mean_s``).

The noise parameters of a real robot's sensors are fitted from its logs by ``spr calibrate sensors``
(:mod:`sim.sensors.calibrate`), which writes them as these config sections.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from mapping.geo import LocalProjection
from robot.config import RobotConfig
from robot.hal import DriveEncoder, GnssFix, ImuReading, SteeringEncoder


def _qadr(model: mujoco.MjModel, joint: str) -> int:
    return int(model.joint(joint).qposadr[0])


@dataclass
class DriveTelemetry:
    """What the motor controller knows about its own output, shared with the encoder: current [A], bus [V]."""

    current_a: float = 0.0
    voltage_v: float = 0.0


class DriveEncoderSim:
    """AS5047P on the drive motor shaft, read by the VESC at ``sensors.encoders.rate_hz``."""

    field = "drive"

    def __init__(
        self, model: mujoco.MjModel, cfg: RobotConfig, rng: np.random.Generator, telemetry: DriveTelemetry
    ):
        self.name = "drive_encoder"
        self.period = 1.0 / cfg.sensors.encoders.rate_hz
        self.cpr = int(cfg.drive.encoder_counts_per_rev)
        self.gear = float(cfg.drive.gear_ratio)
        self._adr = _qadr(model, "spr/diff")
        self._rng = rng
        self._telemetry = telemetry
        self._prev: int | None = None
        e = cfg.sensors.encoders
        self._scale, self._slip_std = float(e.speed_scale), float(e.slip_std)
        self._phi = math.exp(-self.period / e.slip_tau)
        self._slip = 0.0  # the wandering scale error now
        self._angle: float | None = None  # the carrier angle as the odometry has it [rad]
        self._true: float | None = None  # the carrier's angle at the last sample [rad]

    def _odometry_angle(self, data: mujoco.MjData) -> float:
        """The carrier angle [rad] the encoder reads: the true one, or with the odometry's scale errors
        accumulated over the increments since the first reading."""
        true = float(data.qpos[self._adr])
        if self._scale == 1.0 and self._slip_std == 0.0:
            return true
        if self._angle is None:
            self._angle = self._true = true
            return true
        self._angle += (true - self._true) * (self._scale + self._slip)
        self._true = true
        return self._angle

    def counts(self, data: mujoco.MjData) -> int:
        """Cumulative motor-shaft counts now."""
        return int(math.floor(self.gear * self._odometry_angle(data) / (2.0 * math.pi) * self.cpr))

    def reset(self, data: mujoco.MjData) -> None:
        self._angle = self._true = None
        self._prev = self.counts(data)

    def sample(self, model: mujoco.MjModel, data: mujoco.MjData, stamp: float) -> DriveEncoder:
        if self._slip_std > 0.0:
            self._slip = self._phi * self._slip + math.sqrt(1.0 - self._phi**2) * self._slip_std * float(
                self._rng.normal()
            )
        c = self.counts(data)
        prev = c if self._prev is None else self._prev
        self._prev = c
        rpm = (c - prev) / self.cpr / self.period * 60.0
        return DriveEncoder(
            stamp=stamp,
            position_counts=c,
            rpm=float(rpm),
            counts_per_rev=self.cpr,
            gear_ratio=self.gear,
            current_a=float(self._telemetry.current_a),
            voltage_v=float(self._telemetry.voltage_v),
        )

    def close(self) -> None:
        pass


class SteeringEncoderSim:
    """Absolute encoder on the steering axis (virtual bicycle angle, left positive): the angle plus the
    encoder's white output noise (``steering.encoder_noise_counts``), quantised to whole counts."""

    field = "steering"

    def __init__(self, model: mujoco.MjModel, cfg: RobotConfig, rng: np.random.Generator):
        self.name = "steering_encoder"
        self.period = 1.0 / cfg.sensors.encoders.steering_rate_hz
        self.counts_per_turn = 2 ** int(cfg.steering.encoder_bits)
        self.noise_counts = float(cfg.steering.encoder_noise_counts)
        self._adr = _qadr(model, "spr/steer")
        self._rng = rng

    def sample(self, model: mujoco.MjModel, data: mujoco.MjData, stamp: float) -> SteeringEncoder:
        counts = float(data.qpos[self._adr]) / (2.0 * math.pi) * self.counts_per_turn
        if self.noise_counts > 0.0:
            counts += self.noise_counts * float(self._rng.standard_normal())
        raw = int(round(counts))
        return SteeringEncoder(stamp=stamp, angle=raw * 2.0 * math.pi / self.counts_per_turn, raw_counts=raw)

    def close(self) -> None:
        pass


class ImuSim:
    """Gyro [rad/s] and specific force [m/s²] in the IMU frame, with constant bias and white noise."""

    field = "imu"

    def __init__(self, model: mujoco.MjModel, cfg: RobotConfig, rng: np.random.Generator):
        c = cfg.sensors.imu
        self.name = "imu"
        self.period = 1.0 / c.rate_hz
        self.cfg = c
        self.mount = c.mount.to_mount()
        self._gyro = int(model.sensor("spr/imu_gyro").adr[0])
        self._accel = int(model.sensor("spr/imu_accel").adr[0])
        self._rng = rng
        self.gyro_bias = rng.normal(0.0, c.gyro_bias_std, 3) if c.gyro_bias_std > 0 else np.zeros(3)
        self.accel_bias = rng.normal(0.0, c.accel_bias_std, 3) if c.accel_bias_std > 0 else np.zeros(3)

    def sample(self, model: mujoco.MjModel, data: mujoco.MjData, stamp: float) -> ImuReading:
        c = self.cfg
        if c.gyro_bias_walk > 0.0:
            self.gyro_bias = self.gyro_bias + self._rng.normal(0.0, 1.0, 3) * c.gyro_bias_walk * math.sqrt(
                self.period
            )
        g = (
            data.sensordata[self._gyro : self._gyro + 3]
            + self.gyro_bias
            + self._rng.normal(0.0, 1.0, 3) * c.gyro_noise_std
        )
        a = (
            data.sensordata[self._accel : self._accel + 3]
            + self.accel_bias
            + self._rng.normal(0.0, 1.0, 3) * c.accel_noise_std
        )
        return ImuReading(
            stamp=stamp, gyro=tuple(float(x) for x in g), accel=tuple(float(x) for x in a), mount=self.mount
        )

    def close(self) -> None:
        pass


class GnssSim:
    """A low-cost GNSS receiver at site ``spr/gnss``: lat/lon [deg] around the scenario origin."""

    field = "gnss"

    def __init__(
        self, model: mujoco.MjModel, cfg: RobotConfig, rng: np.random.Generator, origin: tuple[float, float]
    ):
        c = cfg.sensors.gnss
        self.name = "gnss"
        self.period = 1.0 / c.rate_hz
        self.cfg = c
        self.projection = LocalProjection(float(origin[0]), float(origin[1]))
        self._site = int(model.site("spr/gnss").id)
        self._rng = rng
        self.bias = rng.normal(0.0, 1.0, 2) * c.bias_std
        self._phi = math.exp(-self.period / c.bias_tau)
        self._random_outage_end = -math.inf  # [s] the random outage in progress ends then

    def in_outage(self, stamp: float) -> bool:
        return any(o.start <= stamp < o.start + o.duration for o in self.cfg.outages)

    def _random_outage(self, stamp: float) -> bool:
        """A random outage starts with probability ``rate × period`` at each sample outside one."""
        c = self.cfg
        if c.outage_rate_per_h <= 0.0:
            return False
        if stamp < self._random_outage_end:
            return True
        if self._rng.random() < c.outage_rate_per_h / 3600.0 * self.period:
            self._random_outage_end = stamp + float(self._rng.exponential(c.outage_mean_s))
            return True
        return False

    def sample(self, model: mujoco.MjModel, data: mujoco.MjData, stamp: float) -> GnssFix | None:
        c = self.cfg
        # the bias wanders whether or not a fix comes out; draws happen in a fixed order (determinism)
        self.bias = self._phi * self.bias + math.sqrt(1.0 - self._phi**2) * c.bias_std * self._rng.normal(
            0.0, 1.0, 2
        )
        noise = self._rng.normal(0.0, 1.0, 2) * c.noise_std
        jump = np.zeros(2)
        if c.multipath_prob > 0.0 and self._rng.random() < c.multipath_prob:
            ang = self._rng.uniform(-math.pi, math.pi)
            jump = c.multipath_jump * np.array([math.cos(ang), math.sin(ang)])
        if self._random_outage(stamp) or self.in_outage(stamp):
            return None
        p = data.site_xpos[self._site]
        xy = p[:2] + self.bias + noise + jump
        lon, lat = self.projection.to_lonlat(xy)[0]
        std = math.hypot(c.noise_std, c.bias_std)
        return GnssFix(
            stamp=stamp, lat=float(lat), lon=float(lon), alt=float(p[2]), std_m=max(std, 0.01), quality=1
        )

    def close(self) -> None:
        pass
