"""The rear-drive robot's acceleration and braking limits, and the tracking floor they set."""

import math

import numpy as np
import pytest

from robot.config import DriveConfig, RobotConfig
from robot.longitudinal import longitudinal_limits
from robot.step_response import slew_limited_response, tracking_rmse

CFG = RobotConfig()


def test_shipped_robot_figures():
    lim = longitudinal_limits(CFG)
    assert lim.accel == pytest.approx(4.14, abs=0.02)  # current-limited: 40 A · 0.11 · 22 / 0.23 m on 98.5 kg
    assert lim.accel < lim.accel_traction  # the rear tyres could take more
    assert lim.decel == pytest.approx(lim.decel_traction) == pytest.approx(3.58, abs=0.02)
    assert lim.lock_current == pytest.approx(32.2, abs=0.3)
    assert lim.mass_eff > CFG.geometry.mass


def test_braking_current_sets_decel_below_lock_and_traction_above():
    lock = longitudinal_limits(CFG).lock_current
    below = longitudinal_limits(CFG, brake_current=0.8 * lock)
    at = longitudinal_limits(CFG, brake_current=lock)
    above = longitudinal_limits(CFG, brake_current=1.2 * lock)
    assert below.decel < at.decel
    assert at.decel == pytest.approx(at.decel_traction, rel=1e-9)  # the two limits meet at the lock current
    assert above.decel == pytest.approx(at.decel, rel=1e-9)
    assert (
        longitudinal_limits(CFG, drive_current=500.0).accel == longitudinal_limits(CFG).accel
    )  # capped at 40 A


def test_friction_scales_traction_and_the_lock_current():
    dry, wet = longitudinal_limits(CFG), longitudinal_limits(CFG, friction=0.6)
    assert wet.decel < dry.decel and wet.lock_current < dry.lock_current
    strong = CFG.model_copy(update={"drive": DriveConfig(max_current_a=200.0)})
    assert longitudinal_limits(strong, friction=0.6).accel == pytest.approx(wet.accel_traction)
    with pytest.raises(ValueError, match="friction"):
        longitudinal_limits(CFG, friction=0.0)


def test_slew_limited_response_is_the_floor():
    t = np.arange(0.0, 6.0, 0.001)
    ref = np.where(t < 1.0, 1.0, np.where(t < 3.0, 1.5, 0.5))
    up, down = 4.0, 3.0
    best = slew_limited_response(t, ref, up, down)
    rate = np.diff(best) / np.diff(t)
    assert rate.max() <= up + 1e-6 and rate.min() >= -down - 1e-6
    assert best[np.searchsorted(t, 1.0 + 0.5 / up + 0.01)] == pytest.approx(1.5)  # reached after Δv / a
    floor = tracking_rmse(ref, best)
    # analytic: each step leaves a triangle of error, ∫e² = Δv² · (Δv / a) / 3
    expect = math.sqrt((0.25 * 0.5 / up / 3 + 1.0 * 1.0 / down / 3) / t[-1])
    assert floor == pytest.approx(expect, rel=0.01)
    # no response within the same rate limits does better: first-order lags, rate-clipped
    for tau in (0.02, 0.05, 0.2):
        y = np.empty_like(ref)
        y[0] = ref[0]
        for i in range(1, len(t)):
            dv = (ref[i] - y[i - 1]) * (1.0 - math.exp(-0.001 / tau))
            y[i] = y[i - 1] + min(max(dv, -down * 0.001), up * 0.001)
        assert tracking_rmse(ref, y) >= floor
    late = slew_limited_response(t, ref, up, down, delay=0.05)
    assert tracking_rmse(ref, late) > floor
    with pytest.raises(ValueError, match="rates"):
        slew_limited_response(t, ref, 0.0, 1.0)
