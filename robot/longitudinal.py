"""Longitudinal limits of the rear-driven robot: how hard it can speed up and brake.

The drive is on the rear axle only, so both limits come from the rear tyres and the drive motor:

* **accel** [m/s²]: the motor's current limit through the gear and tyre radius, minus rolling resistance,
  on the whole inertia (body, reflected rotor ``J_m·G²/r²``, wheels); capped by rear traction, which
  *grows* as the load shifts back: a ≤ μ·(g·a_r/L + a·h/L), a_r the CoM's distance from the front axle.
* **decel** [m/s²]: braking on the rear tyres, whose load *falls* as it shifts forward:
  a·(1 + μ·h/L) = μ·g·a_r/L + C_rr·g. More braking current than ``lock_current`` locks the rear wheels:
  the tyres slide, the wheel encoder no longer measures the speed, and the robot stops no sooner.

With the shipped robot (90 kg, CoM mid-wheelbase 0.35 m up, μ = 1, 40 A, Kt 0.11 N m/A, 22:1, r 0.23 m):
accel ≈ 4.1 m/s² (current-limited), decel ≈ 3.6 m/s² (traction-limited), lock current ≈ 32 A. The MuJoCo
model agrees within 2–5 % (tests/sim/test_longitudinal.py). These limits bound what any speed controller
can track: see :func:`robot.step_response.slew_limited_response`.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["GRAVITY", "WHEEL_INERTIA", "LongitudinalLimits", "longitudinal_limits"]

GRAVITY = 9.81
"""[m/s²]"""
WHEEL_INERTIA = 0.0635
"""[kg m²] one wheel with tyre about its axle (the twin's 3 kg wheel, 2/5·m·r² for r = 0.23 m)."""


@dataclass(frozen=True)
class LongitudinalLimits:
    """accel, decel [m/s²] (both positive) at the given currents; lock_current [A]: braking current at
    which the rear wheels lock; accel_traction, decel_traction [m/s²]: what the rear tyres alone allow;
    mass_eff [kg]: the body plus the rotating parts reflected to the ground."""

    accel: float
    decel: float
    lock_current: float
    accel_traction: float
    decel_traction: float
    mass_eff: float


def longitudinal_limits(
    cfg,
    drive_current: float | None = None,
    brake_current: float | None = None,
    friction: float | None = None,
    wheel_inertia: float = WHEEL_INERTIA,
) -> LongitudinalLimits:
    """The limits of a :class:`robot.config.RobotConfig` on flat ground. ``drive_current`` and
    ``brake_current`` [A] are the speed loop's current limits (default ``drive.max_current_a``, each capped
    by it); ``friction`` (tyre–ground μ) defaults to ``drive.wheel_friction``. The CoM is mid-wheelbase
    (as in the twin's model)."""
    g, dr = cfg.geometry, cfg.drive
    mu = dr.wheel_friction if friction is None else float(friction)
    if not mu > 0.0:
        raise ValueError(f"friction must be positive, got {mu}")
    m, r, L, h = g.mass, g.tire_radius, g.wheelbase, g.com_height
    rear_share = 0.5  # CoM at L/2: a_r / L
    j_rot = dr.motor_inertia * dr.gear_ratio**2 + 4.0 * wheel_inertia
    m_eff = m + j_rot / r**2
    f_roll = dr.rolling_resistance * m * GRAVITY
    i_max = dr.max_current_a
    i_drive = i_max if drive_current is None else min(abs(float(drive_current)), i_max)
    i_brake = i_max if brake_current is None else min(abs(float(brake_current)), i_max)
    kt_g_r = dr.torque_constant * dr.gear_ratio / r  # [N/A] tyre force per motor amp
    a_current = max(0.0, (kt_g_r * i_drive - f_roll) / m_eff)
    # forward traction: rear tyre force μ·N_r, N_r = m (g·share + a·h/L); solve a·m = μ N_r - f_roll
    denom = 1.0 - mu * h / L
    a_traction = (mu * GRAVITY * rear_share - f_roll / m) / denom if denom > 0.0 else float("inf")
    accel = min(a_current, a_traction)
    # braking: tyre force μ·m (g·share - a·h/L) plus rolling resistance decelerate the body
    decel_traction = (mu * GRAVITY * rear_share + f_roll / m) / (1.0 + mu * h / L)
    # the motor brakes the tyre force plus the rotating parts: T·G/r = F_tyre + (j_rot/r²)·a
    f_tyre = mu * m * (GRAVITY * rear_share - decel_traction * h / L)
    lock = (f_tyre + j_rot / r**2 * decel_traction) / kt_g_r
    decel = min(decel_traction, (kt_g_r * i_brake + f_roll) / m_eff)
    return LongitudinalLimits(accel, decel, lock, a_traction, decel_traction, m_eff)
