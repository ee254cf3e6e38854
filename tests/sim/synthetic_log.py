"""A log of a robot with known truth, written with the log writer: an Ackermann robot driving laps of a
rounded rectangle with stops, its drive encoder, steering encoder, IMU and GNSS, and the ``robot.toml``
that replays it (no cameras, scans or route)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mapping.geo import LocalProjection
from robot.hal import DriveEncoder, GnssFix, ImuReading, SensorFrame, SteeringEncoder
from robot.logwriter import LogWriter

ORIGIN = (43.4723, -80.5449)
L, TIRE, GEAR = 0.85, 0.23, 22.0  # the default robot's wheelbase, tyre radius, gear ratio

ROBOT_TOML = """
name = "synthetic"
[origin]
lat = 43.4723
lon = -80.5449
[robot.control]
dt = 0.02
[robot.sensors]
cameras = []
[robot.sensors.lidar]
enabled = false
[robot.sensors.lrf]
enabled = false
[robot.sensors.imu]
mount = { x = 0.0, y = 0.0, z = 0.0 }
[robot.sensors.gnss]
mount = { x = 0.0, y = 0.0, z = 0.0 }
[stack.perception]
cameras = []
segmenter = "classical"
[stack.mapping]
occupancy_source = "footprints"
[stack.localisation]
slam = false
[replay.topics]
imu = "/imu/data"
gnss = "/fix"
joints = "/joint_states"
"""


@dataclass
class Truth:
    t: np.ndarray  # (N,) [s]
    pose: np.ndarray  # (N, 3) x, y, yaw
    speed: np.ndarray  # (N,) [m/s]
    distance: float  # [m] travelled


def write_log(
    folder: Path,
    rng: np.random.Generator,
    duration: float = 120.0,
    gyro_std: float = 0.003,
    gyro_bias: float = 0.002,
    speed_scale: float = 1.0,
    gnss_std: float = 0.3,
    stops: tuple[tuple[float, float], ...] = ((0.0, 6.0), (60.0, 66.0), (114.0, 120.0)),
) -> tuple[Path, Path, Truth]:
    """Write the log and its robot.toml into ``folder``; the drive encoder reads ``speed_scale`` times
    the true speed, the gyro has white noise ``gyro_std`` [rad/s] at 50 Hz and a constant bias, GNSS
    white noise ``gnss_std`` [m] at 5 Hz. Returns (log, robot.toml, truth)."""
    dt = 0.02
    n = int(duration / dt)
    t = 1000.0 + dt * np.arange(1, n + 1)
    rel = t - t[0]
    v = np.full(n, 1.5)
    for a, b in stops:
        v[(rel >= a) & (rel < b)] = 0.0
    v = np.convolve(v, np.ones(25) / 25, mode="same")  # half-second ramps
    delta = np.where((rel % 30.0) > 22.0, 0.35, 0.0)  # straight for 22 s, then a turn, every 30 s
    w = v * np.tan(delta) / L
    pose = np.zeros((n, 3))
    for i in range(1, n):
        x, y, yaw = pose[i - 1]
        m = yaw + 0.5 * w[i] * dt
        pose[i] = (x + v[i] * math.cos(m) * dt, y + v[i] * math.sin(m) * dt, yaw + w[i] * dt)
    proj = LocalProjection(*ORIGIN)
    log = folder / "synthetic_mcap"
    writer = LogWriter(log, "mcap")
    counts = 0.0
    for i in range(n):
        counts += v[i] * speed_scale * dt / (2 * math.pi * TIRE) * GEAR * 16384
        rpm = v[i] * speed_scale / (2 * math.pi * TIRE) * 60.0 * GEAR
        gyro = (0.0, 0.0, float(w[i] + gyro_bias + rng.normal(0.0, gyro_std)))
        gnss = None
        if i % 10 == 9:
            lon, lat = proj.to_lonlat([pose[i, :2] + rng.normal(0.0, gnss_std, 2)])[0]
            gnss = GnssFix(float(t[i]), float(lat), float(lon), 0.0, gnss_std, 1)
        writer.write_frame(
            SensorFrame(
                stamp=float(t[i]),
                drive=DriveEncoder(float(t[i]), int(counts), float(rpm)),
                steering=SteeringEncoder(float(t[i]), float(delta[i])),
                imu=ImuReading(float(t[i]), gyro, (0.0, 0.0, 9.81)),
                gnss=gnss,
            )
        )
    path = writer.close()
    config = folder / "synthetic.robot.toml"
    config.write_text(ROBOT_TOML)
    return path, config, Truth(t, pose, v, float(np.sum(v) * dt))
