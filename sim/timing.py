"""Physics step vs. loop and sensor periods (after dm_control's ``compute_n_steps``)."""

from __future__ import annotations

import math

from robot.config import ConfigError

TOLERANCE = 1e-9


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
