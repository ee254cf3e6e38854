"""The hardware abstraction layer: typed messages and the one ``Robot`` interface (docs/architecture.md,
One control tick).

Three backends implement :class:`Robot`: ``sim`` (MuJoCo, in ``sim/backend.py``), ``replay`` (logs) and
``real`` (drivers). The stack never asks which one it has.

Time: every message carries ``stamp`` [s] of the backend's clock (sim time or robot clock).
A :class:`SensorFrame` returned by :meth:`Robot.read` holds only the readings that are *new* since the
previous ``read()``; each field is optional because each sensor runs at its own rate and may drop out.
Ground truth never appears here: the sim backend offers it through a separate accessor used for scoring.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from typing import Protocol, runtime_checkable

import numpy as np

from perception.geometry import CameraIntrinsics, Mount

__all__ = [
    "ActuatorCommand",
    "CameraImage",
    "CameraIntrinsics",
    "DriveEncoder",
    "DriveMode",
    "GnssFix",
    "HardwareFault",
    "ImuReading",
    "LaserScan",
    "Mount",
    "OdometryTwist",
    "Robot",
    "SensorFrame",
    "SteeringEncoder",
]


@dataclass(frozen=True, eq=False)
class CameraImage:
    """One camera exposure.

    image: H×W×3 uint8 RGB. depth: optional H×W float32 [m] aligned with ``image``; 0 or NaN = invalid.
    intrinsics describe ``image`` as delivered; extrinsics is the camera body mount in ``base_link``
    (optical axis = body x; see ``perception.geometry.R_BODY_FROM_OPTICAL``).
    """

    stamp: float
    name: str
    image: np.ndarray
    intrinsics: CameraIntrinsics
    extrinsics: Mount
    depth: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class LaserScan:
    """A planar scan (``sensor_msgs/LaserScan`` layout).

    Beam i points at ``angle_min + i * angle_increment`` [rad] about the sensor body z axis, in the body
    x–y plane; the mount orients that plane (horizontal for the LiDAR; for the vertical LRF the mount turns
    it into the ``base_link`` y–z plane). ranges [m] float32, NaN for no return; intensities (same length,
    arbitrary units, 0–1 in sim) where the sensor reports them.
    """

    stamp: float
    frame: str  # "lidar" or "lrf"
    angle_min: float
    angle_increment: float
    ranges: np.ndarray
    range_min: float
    range_max: float
    mount: Mount
    intensities: np.ndarray | None = None

    def __post_init__(self) -> None:
        # float32, as sensor_msgs/LaserScan carries them: a scan written to a log replays bit for bit
        for name in ("angle_min", "angle_increment", "range_min", "range_max"):
            object.__setattr__(self, name, float(np.float32(getattr(self, name))))

    @property
    def angles(self) -> np.ndarray:
        return self.angle_min + self.angle_increment * np.arange(len(self.ranges))


@dataclass(frozen=True)
class DriveEncoder:
    """Motor-shaft encoder of the drive (AS5047P via the VESC).

    position_counts: cumulative counts, ``counts_per_rev`` per motor revolution (14-bit: 16384), signed.
    rpm: motor shaft speed [rev/min] as the motor controller reports it (from count differences).
    gear_ratio: motor revolutions per wheel revolution (22:1 differential).
    """

    stamp: float
    position_counts: int
    rpm: float
    counts_per_rev: int = 16384
    gear_ratio: float = 22.0
    current_a: float = 0.0
    voltage_v: float = 0.0
    fault: int = 0


@dataclass(frozen=True)
class SteeringEncoder:
    """Absolute steering encoder: the virtual (bicycle) steering angle [rad], left positive, quantised."""

    stamp: float
    angle: float
    raw_counts: int = 0
    fault: int = 0


@dataclass(frozen=True)
class ImuReading:
    """IMU in its mount: angular velocity [rad/s] and specific force [m/s²], both (3,) in the IMU frame."""

    stamp: float
    gyro: tuple[float, float, float]
    accel: tuple[float, float, float]
    mount: Mount = Mount()


@dataclass(frozen=True)
class GnssFix:
    """A GNSS fix: WGS84 lat/lon [deg], alt [m]; 1σ horizontal std [m]; fix quality (0 = no fix)."""

    stamp: float
    lat: float
    lon: float
    alt: float = 0.0
    std_m: float = 1.0
    quality: int = 1


@dataclass(frozen=True)
class OdometryTwist:
    """Generic odometry from robots without a steering encoder: forward speed [m/s], yaw rate [rad/s]."""

    stamp: float
    v: float
    yaw_rate: float


@dataclass(frozen=True, eq=False)
class SensorFrame:
    """Everything new since the last ``Robot.read()``, each field optional and time-stamped."""

    stamp: float
    cameras: tuple[CameraImage, ...] = ()
    lidar: LaserScan | None = None
    lrf: LaserScan | None = None
    drive: DriveEncoder | None = None
    steering: SteeringEncoder | None = None
    imu: ImuReading | None = None
    gnss: GnssFix | None = None
    odom: OdometryTwist | None = None
    estop_pressed: bool = False
    faults: tuple[str, ...] = ()

    def camera(self, name: str) -> CameraImage | None:
        for c in self.cameras:
            if c.name == name:
                return c
        return None


class DriveMode(StrEnum):
    """How ``ActuatorCommand.drive_value`` is to be read by the drive motor controller."""

    CURRENT = "current"  # motor phase current [A], signed (VESC SET_CURRENT)
    DUTY = "duty"  # duty cycle in [-1, 1] (VESC SET_DUTY)
    BRAKE = "brake"  # regenerative brake current [A], >= 0 (VESC SET_CURRENT_BRAKE)
    RPM = "rpm"  # the VESC's own speed loop: motor ERPM/pole-pairs = rev/min (option, documented)


@dataclass(frozen=True)
class ActuatorCommand:
    """Low-level efforts, as the real controllers take them.

    drive_value: per ``drive_mode``. steering_pwm: Roboclaw PWM in [-1, 1] (positive turns left).
    estop: True cuts the drive (the normally-closed relays open) and zeroes the steering PWM.
    """

    stamp: float
    drive_mode: DriveMode = DriveMode.CURRENT
    drive_value: float = 0.0
    steering_pwm: float = 0.0
    estop: bool = False

    @classmethod
    def stop(cls, stamp: float, estop: bool = False) -> ActuatorCommand:
        return cls(stamp=stamp, drive_mode=DriveMode.BRAKE, drive_value=0.0, steering_pwm=0.0, estop=estop)


class HardwareFault(RuntimeError):
    """A device reported a fault or stopped answering."""


@runtime_checkable
class Robot(Protocol):
    """The one interface every backend implements."""

    def read(self) -> SensorFrame:
        """Readings that arrived since the previous call (each field optional)."""
        ...

    def send(self, cmd: ActuatorCommand) -> None:
        """Apply low-level efforts; they hold until the next ``send``."""
        ...

    def clock(self) -> float:
        """Backend time [s] (sim time, log time or robot monotonic clock)."""
        ...

    def sleep_until(self, t: float) -> None:
        """Advance to time ``t`` [s]: step physics (sim), advance the log (replay) or wait (real)."""
        ...

    def close(self) -> None: ...


@dataclass
class FaultLog:
    """Faults with time and cause, shared by safety and drivers."""

    entries: list[tuple[float, str, str]] = field(default_factory=list)

    def add(self, stamp: float, source: str, cause: str) -> None:
        self.entries.append((float(stamp), source, cause))

    def __len__(self) -> int:
        return len(self.entries)
