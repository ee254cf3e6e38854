"""Step-response and tracking figures of a recorded closed-loop response (docs/architecture.md,
Metrics).

Definitions (the same as python-control's ``step_info`` for a step from 0, on the samples, without
interpolation, so the two agree exactly on a response starting at 0):

- the response is normalised z = (y - y0) / (y_final - y0), y0 the initial value, y_final the final value
  (by default the mean over the last ``final_fraction`` of the samples);
- rise time [s]: first sample with z ≥ 0.9 minus first sample with z ≥ 0.1;
- overshoot [%]: 100 · (max z - 1), 0 if never above 1;
- settling time [s]: time (from t[0]) of the first sample after the last one with |z - 1| ≥ 0.02;
- steady-state error: setpoint - y_final, in the unit of y.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["StepMetrics", "effort", "slew_limited_response", "step_metrics", "tracking_rmse"]


@dataclass(frozen=True)
class StepMetrics:
    """rise_time [s], overshoot [%], settling_time [s] (NaN = never settled), steady_state_error and
    final_value in y's unit, peak (max of the normalised response, 1 = no overshoot), peak_time [s]."""

    rise_time: float
    overshoot: float
    settling_time: float
    steady_state_error: float
    final_value: float
    peak: float
    peak_time: float


def step_metrics(
    t: np.ndarray,
    y: np.ndarray,
    setpoint: float,
    y0: float | None = None,
    y_final: float | None = None,
    final_fraction: float = 0.05,
    settle_band: float = 0.02,
    rise_limits: tuple[float, float] = (0.1, 0.9),
) -> StepMetrics:
    """Figures of a step response sampled at times t [s] (t[0] = step instant) with outputs y.

    y0 defaults to y[0]; y_final to the mean of the last ``final_fraction`` of the samples.
    A response that never reaches a rise limit gets rise_time = NaN.
    """
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    if t.shape != y.shape or t.ndim != 1 or len(t) < 2:
        raise ValueError("t and y must be 1-D arrays of the same length (>= 2)")
    y0 = float(y[0]) if y0 is None else float(y0)
    if y_final is None:
        n = max(1, int(round(final_fraction * len(y))))
        y_final = float(np.mean(y[-n:]))
    span = y_final - y0
    if abs(span) < 1e-12:
        nan = math.nan
        return StepMetrics(nan, nan, nan, float(setpoint - y_final), y_final, nan, nan)
    z = (y - y0) / span

    def first(cond: np.ndarray) -> int | None:
        idx = np.nonzero(cond)[0]
        return int(idx[0]) if idx.size else None

    lo, hi = first(z >= rise_limits[0]), first(z >= rise_limits[1])
    rise = float(t[hi] - t[lo]) if lo is not None and hi is not None else math.nan
    outside = np.nonzero(np.abs(z - 1.0) >= settle_band)[0]
    settled = 0 if outside.size == 0 else int(outside[-1]) + 1
    settling = float(t[settled] - t[0]) if settled < len(t) else math.nan
    ipk = int(np.argmax(z))
    overshoot = max(0.0, 100.0 * (float(z[ipk]) - 1.0))
    return StepMetrics(
        rise_time=rise,
        overshoot=overshoot,
        settling_time=settling,
        steady_state_error=float(setpoint - y_final),
        final_value=y_final,
        peak=float(z[ipk]),
        peak_time=float(t[ipk] - t[0]),
    )


def tracking_rmse(reference: np.ndarray, measured: np.ndarray) -> float:
    """Root-mean-square of reference - measured (same unit)."""
    r = np.asarray(reference, dtype=float)
    m = np.asarray(measured, dtype=float)
    if r.shape != m.shape:
        raise ValueError(f"shapes differ: {r.shape} vs {m.shape}")
    return float(np.sqrt(np.mean((r - m) ** 2)))


def effort(u: np.ndarray, u_max: float) -> float:
    """Control effort of a command trace u: RMS of u / u_max plus RMS of its sample-to-sample change / u_max
    (penalises both large and chattering commands; dimensionless)."""
    u = np.asarray(u, dtype=float) / float(u_max)
    du = np.diff(u) if len(u) > 1 else np.zeros(1)
    return float(np.sqrt(np.mean(u**2)) + np.sqrt(np.mean(du**2)))


def slew_limited_response(
    t: np.ndarray,
    reference: np.ndarray,
    rise_rate: float,
    fall_rate: float,
    delay: float = 0.0,
    y0: float | None = None,
) -> np.ndarray:
    """The closest any plant can follow ``reference`` when its output slews at most ``rise_rate`` up and
    ``fall_rate`` down [unit/s] and it sees the reference ``delay`` [s] late: at each sample the output
    moves as far toward the (delayed) reference as the rates allow. For a piecewise-constant reference
    this is pointwise optimal, so the RMSE of ``reference`` against it is a floor for every controller
    of that plant (e.g. the speed loop under the drive's acceleration and braking limits,
    :func:`robot.longitudinal.longitudinal_limits`). t [s] increasing; y0 defaults to reference[0]."""
    t = np.asarray(t, dtype=float)
    r = np.asarray(reference, dtype=float)
    if t.shape != r.shape or t.ndim != 1 or len(t) == 0:
        raise ValueError(f"t and reference must be equal-length 1-D arrays, got {t.shape} and {r.shape}")
    if not (rise_rate > 0.0 and fall_rate > 0.0 and delay >= 0.0):
        raise ValueError(
            f"rates must be positive and delay non-negative, got {rise_rate}, {fall_rate}, {delay}"
        )
    seen = np.interp(t - delay, t, r, left=r[0]) if delay > 0.0 else r
    y = np.empty_like(r)
    y[0] = r[0] if y0 is None else float(y0)
    dt = np.diff(t)
    for i in range(1, len(t)):
        y[i] = min(max(seen[i], y[i - 1] - fall_rate * dt[i - 1]), y[i - 1] + rise_rate * dt[i - 1])
    return y
