"""A discrete PID loop as the motor controllers run it.

Output = kp·e + I + kd·D + feedforward·setpoint, where e = setpoint − measurement [loop units],
I is the integral term kept in *output* units (so changing ki does not make the output jump), and D is the
derivative of the **negative measurement** (no kick on a set-point step) through a first-order low-pass
with corner ``d_filter_hz``. The output is clamped to [out_min, out_max] and its change limited to
``rate_limit`` per second. Anti-windup is conditional integration (clamping): the integrator only moves
when the output is not saturated or when the new error drives it back out of saturation; the integral term
itself is kept inside the output range.
"""

from __future__ import annotations

import math

from robot.config import PidConfig


class PID:
    """A PID loop with gains from :class:`robot.config.PidConfig`; call :meth:`update` once per period."""

    def __init__(self, gains: PidConfig) -> None:
        self.gains = gains
        self.reset()

    def reset(self, output: float = 0.0) -> None:
        """Forget the history; the next output starts from ``output`` (held in the integrator)."""
        g = self.gains
        self._i = float(min(max(output, g.out_min), g.out_max))
        self._d = 0.0
        self._prev_meas: float | None = None
        self._last_out = self._i
        self._last_err = 0.0
        self._last_sp = 0.0

    @property
    def output(self) -> float:
        """The last output [output units]."""
        return self._last_out

    @property
    def integral(self) -> float:
        """The integral term [output units]."""
        return self._i

    def set_gains(self, gains: PidConfig) -> None:
        """Switch gains bumplessly: the integral term absorbs the change of the P, D and feed-forward terms
        so that the output computed from the last error equals the last output."""
        old = self.gains
        self.gains = gains
        if self._prev_meas is None:
            self._i = float(min(max(self._i, gains.out_min), gains.out_max))
            return
        old_rest = old.kp * self._last_err + old.kd * self._d + old.feedforward * self._last_sp
        new_rest = gains.kp * self._last_err + gains.kd * self._d + gains.feedforward * self._last_sp
        self._i = self._i + old_rest - new_rest

    def update(self, setpoint: float, measurement: float, dt: float) -> float:
        """One loop period: set-point and measurement [loop units], period ``dt`` [s] -> output."""
        if not dt > 0.0 or not math.isfinite(dt):
            raise ValueError(f"PID dt must be a positive finite period, got {dt}")
        g = self.gains
        err = setpoint - measurement
        # derivative on measurement, first-order low-pass (exact discretisation of 1/(tau s + 1))
        raw_d = 0.0 if self._prev_meas is None else -(measurement - self._prev_meas) / dt
        alpha = 1.0 - math.exp(-2.0 * math.pi * g.d_filter_hz * dt)
        self._d += alpha * (raw_d - self._d)
        self._prev_meas = measurement

        rest = g.kp * err + g.kd * self._d + g.feedforward * setpoint
        i_new = self._i + g.ki * err * dt
        unsat = rest + i_new
        # limits: output clamp, then rate limit around the last output
        lo, hi = g.out_min, g.out_max
        if math.isfinite(g.rate_limit):
            lo = max(lo, self._last_out - g.rate_limit * dt)
            hi = min(hi, self._last_out + g.rate_limit * dt)
            if lo > hi:  # the last output was outside a new, narrower range: move toward it at the rate limit
                lo = hi = min(max(self._last_out, g.out_min), g.out_max)
        out = min(max(unsat, lo), hi)
        # conditional integration: keep the new integral unless it pushes further into saturation
        if (unsat > hi and err > 0.0) or (unsat < lo and err < 0.0):
            pass
        else:
            self._i = i_new
        self._i = min(max(self._i, g.out_min), g.out_max)
        self._last_out = out
        self._last_err = err
        self._last_sp = setpoint
        return out
