"""The low-level loops on top of the HAL: set-points in, efforts out (docs/architecture.md,
One control tick).

* Speed loop (what the VESC would run): forward speed [m/s] measured from the drive encoder,
  v = rpm/60 · 2π / gear_ratio · tire_radius, PID → motor phase current [A] (``DriveMode.CURRENT``),
  at ``control.speed.rate_hz``.
* Steering loop (the Teensy's): virtual steering angle [rad] from the absolute steering encoder, PID →
  Roboclaw PWM in [-1, 1], at ``control.steering.rate_hz``.

Each loop runs only when its period has elapsed and holds its output in between; until a loop has a
measurement its output is zero. The same code runs in sim and on the robot, so gains tuned in the twin
are the gains the robot runs. Set-points are clamped to ±``control.max_speed`` and ±``geometry.max_steer``.
:func:`run_loops_until` drives a HAL robot on fixed set-points, each loop at its own rate.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from robot.config import RobotConfig
from robot.hal import ActuatorCommand, DriveMode, Robot, SensorFrame
from robot.kinematics import speed_from_rpm
from robot.pid import PID

_EPS = 1e-9


class _Loop:
    def __init__(self, pid: PID, rate_hz: float) -> None:
        self.pid = pid
        self.period = 1.0 / rate_hz
        self.last: float | None = None
        self.output = 0.0

    def due(self, now: float) -> bool:
        return self.last is None or now >= self.last + self.period - _EPS

    def next_time(self) -> float:
        return 0.0 if self.last is None else self.last + self.period

    def run(self, sp: float, meas: float | None, now: float) -> None:
        if not self.due(now):
            return
        if meas is None:  # nothing measured yet: output stays zero, try again next period
            self.last = now
            return
        dt = self.period if self.last is None else now - self.last
        self.output = self.pid.update(sp, meas, dt)
        self.last = now


class LowLevelController:
    """Speed and steering PIDs from ``cfg.control``; call :meth:`update` with each new frame."""

    def __init__(self, cfg: RobotConfig) -> None:
        self.cfg = cfg
        self._speed = _Loop(PID(cfg.control.speed), cfg.control.speed.rate_hz)
        self._steer = _Loop(PID(cfg.control.steering), cfg.control.steering.rate_hz)
        self._v: float | None = None
        self._delta: float | None = None

    @property
    def speed(self) -> float | None:
        """Last measured forward speed [m/s] (from the drive encoder), None before the first reading."""
        return self._v

    @property
    def steering(self) -> float | None:
        """Last measured steering angle [rad], None before the first reading."""
        return self._delta

    @property
    def speed_pid(self) -> PID:
        return self._speed.pid

    @property
    def steering_pid(self) -> PID:
        return self._steer.pid

    def next_update_time(self) -> float:
        """The earliest time [s] at which a loop is due."""
        return min(self._speed.next_time(), self._steer.next_time())

    def reset(self) -> None:
        for loop in (self._speed, self._steer):
            loop.pid.reset()
            loop.last = None
            loop.output = 0.0
        self._v = self._delta = None

    def update(self, frame: SensorFrame, speed_sp: float, steer_sp: float, now: float) -> ActuatorCommand:
        """Take new encoder readings from ``frame``, run the loops that are due at ``now`` [s], and
        return the efforts: drive current [A] and steering PWM. speed_sp [m/s], steer_sp [rad]."""
        if frame.drive is not None:
            d = frame.drive
            self._v = speed_from_rpm(d.rpm, d.gear_ratio, self.cfg.geometry.tire_radius)
        if frame.steering is not None:
            self._delta = frame.steering.angle
        vmax = self.cfg.control.max_speed
        smax = self.cfg.geometry.max_steer
        v_sp = min(max(float(speed_sp), -vmax), vmax) if math.isfinite(speed_sp) else 0.0
        d_sp = min(max(float(steer_sp), -smax), smax) if math.isfinite(steer_sp) else 0.0
        self._speed.run(v_sp, self._v, now)
        self._steer.run(d_sp, self._delta, now)
        return ActuatorCommand(
            stamp=now,
            drive_mode=DriveMode.CURRENT,
            drive_value=self._speed.output,
            steering_pwm=self._steer.output,
        )


def run_loops_until(
    robot: Robot,
    ll: LowLevelController,
    t_end: float,
    speed_sp: float,
    steer_sp: float,
    on_frame: Callable[[SensorFrame], None] | None = None,
) -> ActuatorCommand | None:
    """Run ``ll``'s loops on ``robot`` until ``t_end`` [s] of its clock on fixed set-points (speed [m/s],
    steer [rad]): sleep to the next due update, read a frame (given to ``on_frame`` first), send the loops'
    command. Returns the last command sent, None if no loop was due before ``t_end``."""
    cmd = None
    while True:
        t_next = max(ll.next_update_time(), robot.clock())
        if t_next > t_end + 1e-9:
            return cmd
        robot.sleep_until(t_next)
        frame = robot.read()
        if on_frame is not None:
            on_frame(frame)
        cmd = ll.update(frame, speed_sp, steer_sp, robot.clock())
        robot.send(cmd)
