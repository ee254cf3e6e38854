"""Physics step vs. loop and sensor periods (after dm_control's ``compute_n_steps``)."""

from __future__ import annotations

import math

from robot.config import ConfigError, RobotConfig

TOLERANCE = 1e-9
# [s] the physics step of a patrol (spr run, patrol, record): the LRF (40 Hz), the steering loop (250 Hz)
# and the VESC telemetry (100 Hz) share 1 ms
PATROL_PHYSICS_DT = 0.001


def substeps(period: float, physics_dt: float, what: str = "period") -> int:
    """Number of physics steps in ``period`` [s]; ConfigError unless it is a whole multiple of ``physics_dt``.

    ``what`` names the setting in the error message (e.g. ``"sensors.imu.rate_hz"``).
    """
    if not (physics_dt > 0.0 and math.isfinite(physics_dt)):
        raise ConfigError(f"physics_dt: must be a positive finite step (got {physics_dt!r})")
    if not (period > 0.0 and math.isfinite(period)):
        raise ConfigError(f"{what}: period must be positive and finite (got {period!r})")
    n = round(period / physics_dt)
    if n < 1 or abs(n * physics_dt - period) > TOLERANCE:
        raise ConfigError(
            f"{what}: period {period!r} s is not a whole multiple of the physics step {physics_dt!r} s"
        )
    return int(n)


def check_patrol_periods(cfg: RobotConfig, physics_dt: float = PATROL_PHYSICS_DT) -> None:
    """ConfigError unless the control tick and the period of every enabled sensor of the robot ``cfg``
    are whole multiples of a patrol's physics step (the message names the setting)."""
    s = cfg.sensors
    periods = {"robot.control.dt": cfg.control.dt}
    for i, cam in enumerate(s.cameras):
        if cam.enabled:
            periods[f"robot.sensors.cameras.{i}.rate_hz"] = 1.0 / cam.rate_hz
    for name in ("lidar", "lrf", "imu", "gnss"):
        sensor = getattr(s, name)
        if sensor.enabled:
            periods[f"robot.sensors.{name}.rate_hz"] = 1.0 / sensor.rate_hz
    periods["robot.sensors.encoders.rate_hz"] = 1.0 / s.encoders.rate_hz
    periods["robot.sensors.encoders.steering_rate_hz"] = 1.0 / s.encoders.steering_rate_hz
    for what, period in periods.items():
        substeps(period, physics_dt, what)
