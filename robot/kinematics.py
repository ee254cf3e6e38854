"""Kinematic bicycle model on the rear axle.

The reference point is ``base_link``: the rear-axle centre on the ground, x forward, y left. The front
(virtual, bicycle) wheel sits ``wheelbase`` ahead and is steered by ``steer`` [rad], left positive.
With no slip the rear axle moves along its heading and turns at

    yaw_rate = v * tan(steer) / wheelbase        curvature = tan(steer) / wheelbase   [1/m]

State vector layout (for the EKF): ``[x, y, yaw, v]`` = x [m], y [m] in ``map``, yaw [rad] (ENU, CCW
from x), v [m/s] forward speed of the rear axle (negative when reversing).

The driven rear wheels roll without slip, so the drive motor's speed and ``v`` convert into each other
through the gear ratio and the tyre radius (:func:`speed_from_rpm`, :func:`rpm_from_speed`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from perception.geometry import Pose2, wrap_angle

__all__ = [
    "BicycleInput",
    "BicycleParams",
    "BicycleState",
    "curvature_from_steer",
    "jacobians",
    "min_turning_radius",
    "min_turning_radius_midpoint",
    "rpm_from_speed",
    "speed_from_rpm",
    "steer_from_curvature",
    "step",
    "yaw_rate",
]


@dataclass(frozen=True)
class BicycleParams:
    """wheelbase [m]; max_steer [rad] (symmetric); max_speed [m/s] (|v| clip, inf = none)."""

    wheelbase: float = 0.85
    max_steer: float = math.radians(35.0)
    max_speed: float = math.inf

    @classmethod
    def from_config(cls, cfg) -> BicycleParams:
        """From a :class:`robot.config.RobotConfig` (geometry.wheelbase, geometry.max_steer_deg)."""
        return cls(wheelbase=cfg.geometry.wheelbase, max_steer=cfg.geometry.max_steer)


@dataclass(frozen=True)
class BicycleState:
    """x [m], y [m], yaw [rad] of the rear axle in ``map``; v [m/s] forward speed."""

    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0
    v: float = 0.0

    @property
    def pose(self) -> Pose2:
        return Pose2(self.x, self.y, self.yaw)

    def as_array(self) -> np.ndarray:
        return np.array([self.x, self.y, self.yaw, self.v])


@dataclass(frozen=True)
class BicycleInput:
    """Either a speed ``v`` [m/s] held over the step, or an acceleration ``accel`` [m/s²]; steer [rad].

    Give exactly one of ``v`` and ``accel``.
    """

    steer: float = 0.0
    v: float | None = None
    accel: float | None = None

    def __post_init__(self) -> None:
        if (self.v is None) == (self.accel is None):
            raise ValueError("BicycleInput needs exactly one of v and accel")


def clamp(value: float, limit: float) -> float:
    """``value`` limited to [-limit, limit] (NaN stays NaN), as a float: the per-tick limits of speed and
    steering, where a numpy call costs more than the arithmetic."""
    return float(min(max(value, -limit), limit))


def curvature_from_steer(steer: float, wheelbase: float) -> float:
    """Path curvature [1/m] of the rear axle for a bicycle steering angle [rad]."""
    return math.tan(steer) / wheelbase


def steer_from_curvature(curvature: float, wheelbase: float) -> float:
    """Bicycle steering angle [rad] that makes the rear axle follow ``curvature`` [1/m]."""
    return math.atan(curvature * wheelbase)


def yaw_rate(v: float, steer: float, wheelbase: float) -> float:
    """Yaw rate [rad/s] at speed v [m/s] and steer [rad]."""
    return v * math.tan(steer) / wheelbase


def min_turning_radius(wheelbase: float, max_steer: float) -> float:
    """Minimum turning radius [m] of the rear-axle centre: L / tan(max_steer)."""
    return wheelbase / math.tan(max_steer)


def min_turning_radius_midpoint(wheelbase: float, max_steer: float) -> float:
    """Minimum turning radius [m] of the wheelbase midpoint: sqrt(R_rear² + (L/2)²) (thesis: 1.29 m)."""
    return math.hypot(min_turning_radius(wheelbase, max_steer), wheelbase / 2.0)


def speed_from_rpm(rpm: float, gear_ratio: float, tire_radius: float) -> float:
    """Forward speed [m/s] from the drive motor speed ``rpm`` [rev/min] through ``gear_ratio`` [motor revs
    per wheel rev] to tyres of ``tire_radius`` [m], without slip (inverse of :func:`rpm_from_speed`)."""
    return rpm * 2.0 * math.pi / 60.0 / gear_ratio * tire_radius


def rpm_from_speed(speed: float, gear_ratio: float, tire_radius: float) -> float:
    """Drive motor speed [rev/min] for a forward ``speed`` [m/s] through ``gear_ratio`` [motor revs per
    wheel rev] to tyres of ``tire_radius`` [m], without slip (inverse of :func:`speed_from_rpm`)."""
    return speed / (2.0 * math.pi * tire_radius) * 60.0 * gear_ratio


def step(
    state: BicycleState, u: BicycleInput, dt: float, params: BicycleParams = BicycleParams()
) -> BicycleState:
    """Advance the bicycle by dt [s], steer clipped to ±max_steer and |v| to max_speed.

    Speed input: v held over dt, the rear axle moves on the exact arc of curvature tan(steer)/L.
    Acceleration input: v(t) = v0 + accel·t; the arc is integrated with the mean speed over the step
    (exact for the distance travelled, the heading change follows it).
    """
    steer = float(np.clip(u.steer, -params.max_steer, params.max_steer))
    if u.v is not None:
        v0 = v1 = float(np.clip(u.v, -params.max_speed, params.max_speed))
    else:
        v0 = state.v
        v1 = float(np.clip(state.v + u.accel * dt, -params.max_speed, params.max_speed))
    dist = 0.5 * (v0 + v1) * dt
    k = curvature_from_steer(steer, params.wheelbase)
    dyaw = k * dist
    if abs(dyaw) < 1e-9:
        dx = dist * (math.cos(state.yaw) - 0.5 * dyaw * math.sin(state.yaw))
        dy = dist * (math.sin(state.yaw) + 0.5 * dyaw * math.cos(state.yaw))
    else:
        dx = (math.sin(state.yaw + dyaw) - math.sin(state.yaw)) / k
        dy = (math.cos(state.yaw) - math.cos(state.yaw + dyaw)) / k
    return BicycleState(state.x + dx, state.y + dy, float(wrap_angle(state.yaw + dyaw)), v1)


def jacobians(
    state: BicycleState, accel: float, steer: float, dt: float, params: BicycleParams = BicycleParams()
) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians of the Euler-discretised model for an EKF on ``[x, y, yaw, v]``, input ``[accel, steer]``.

    x' = x + v cosψ dt,  y' = y + v sinψ dt,  ψ' = ψ + v tanδ / L dt,  v' = v + a dt, so

        F = ∂f/∂s = [[1, 0, -v sinψ dt, cosψ dt],      G = ∂f/∂u = [[0,  0],
                     [0, 1,  v cosψ dt, sinψ dt],                    [0,  0],
                     [0, 0,  1,         tanδ/L dt],                  [0,  v dt / (L cos²δ)],
                     [0, 0,  0,         1]]                          [dt, 0]]
    """
    c, s = math.cos(state.yaw), math.sin(state.yaw)
    L, v = params.wheelbase, state.v
    F = np.array(
        [
            [1.0, 0.0, -v * s * dt, c * dt],
            [0.0, 1.0, v * c * dt, s * dt],
            [0.0, 0.0, 1.0, math.tan(steer) / L * dt],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )
    G = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, v * dt / (L * math.cos(steer) ** 2)], [dt, 0.0]])
    del accel  # the linearisation does not depend on the acceleration itself
    return F, G
