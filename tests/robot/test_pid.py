import math

import pytest

from robot.config import PidConfig
from robot.pid import PID


def _plant_run(pid, setpoints, dt=0.01, tau=0.2, gain=1.0, x0=0.0):
    """First-order plant x' = (gain*u - x)/tau driven by the PID; returns (xs, us)."""
    x, xs, us = x0, [], []
    for sp in setpoints:
        u = pid.update(sp, x, dt)
        x += dt * (gain * u - x) / tau
        xs.append(x)
        us.append(u)
    return xs, us


def test_tracks_a_step_on_a_first_order_plant():
    pid = PID(PidConfig(kp=2.0, ki=5.0, rate_hz=100.0, out_min=-10.0, out_max=10.0))
    xs, _ = _plant_run(pid, [1.0] * 500)
    assert abs(xs[-1] - 1.0) < 1e-3


def test_output_limits_and_rate_limit_respected():
    pid = PID(PidConfig(kp=100.0, ki=50.0, rate_hz=100.0, out_min=-2.0, out_max=3.0, rate_limit=10.0))
    dt = 0.01
    _, us = _plant_run(pid, [5.0] * 100 + [-5.0] * 100, dt=dt)
    assert max(us) <= 3.0 + 1e-12 and min(us) >= -2.0 - 1e-12
    steps = [abs(b - a) for a, b in zip([0.0] + us[:-1], us)]
    assert max(steps) <= 10.0 * dt + 1e-12
    assert max(us) == pytest.approx(3.0) and min(us) == pytest.approx(-2.0)


def test_anti_windup_recovers_quickly_after_saturation():
    gains = PidConfig(kp=1.0, ki=10.0, rate_hz=100.0, out_min=-1.0, out_max=1.0)
    # plant can only reach 1.0 (gain 1, u<=1): a set-point of 3 saturates for 5 s, then drops to 0.5
    pid = PID(gains)
    xs, us = _plant_run(pid, [3.0] * 500 + [0.5] * 300)
    assert pid.integral <= 1.0
    # once the set-point drops, the output leaves saturation within a few periods
    leave = next(i for i, u in enumerate(us[500:]) if u < 0.99)
    assert leave < 5
    assert abs(xs[-1] - 0.5) < 0.01
    # without the clamp the integral would be ~ ki * 2 * 5 s = 100 -> output pinned for seconds
    assert max(xs[500 + 100 :]) < 0.6


def test_no_derivative_kick_on_setpoint_step():
    pid = PID(PidConfig(kp=0.0, ki=0.0, kd=1.0, rate_hz=100.0, out_min=-100.0, out_max=100.0))
    for _ in range(10):
        pid.update(0.0, 0.0, 0.01)
    assert pid.update(10.0, 0.0, 0.01) == 0.0  # set-point step, measurement still: no kick
    out = pid.update(10.0, 0.1, 0.01)  # measurement rises -> derivative term acts against it
    assert out < 0.0


def test_derivative_is_low_pass_filtered():
    pid = PID(PidConfig(kp=0.0, kd=1.0, rate_hz=1000.0, out_min=-1e6, out_max=1e6, d_filter_hz=5.0))
    pid.update(0.0, 0.0, 0.001)
    first = pid.update(0.0, 1.0, 0.001)  # a 1-unit jump: raw derivative -1000
    alpha = 1 - math.exp(-2 * math.pi * 5 * 0.001)
    assert first == pytest.approx(-1000.0 * alpha) and abs(first) < 50.0


def test_bumpless_gain_change():
    g1 = PidConfig(kp=2.0, ki=5.0, kd=0.1, rate_hz=100.0, out_min=-10.0, out_max=10.0, feedforward=0.5)
    g2 = PidConfig(kp=6.0, ki=1.0, kd=0.3, rate_hz=100.0, out_min=-10.0, out_max=10.0, feedforward=0.1)
    pid = PID(g1)
    x = 0.0
    for _ in range(8):
        meas = x
        u = pid.update(1.0, meas, 0.01)
        x += 0.01 * (u - x) / 0.2
    before = pid.output
    pid.set_gains(g2)
    after = pid.update(1.0, meas, 1e-9)  # same measurement, essentially no time: no jump
    assert after == pytest.approx(before, abs=1e-3)
    # and a naive switch would have jumped
    assert abs((g2.kp - g1.kp) * (1.0 - meas)) > 0.5


def test_feedforward_and_reset():
    pid = PID(PidConfig(kp=0.0, rate_hz=100.0, out_min=-10.0, out_max=10.0, feedforward=2.0))
    assert pid.update(1.5, 0.0, 0.01) == pytest.approx(3.0)
    pid.reset(output=4.0)
    assert pid.output == 4.0 and pid.integral == 4.0


def test_rejects_bad_dt():
    pid = PID(PidConfig(kp=1.0, rate_hz=100.0, out_min=-1.0, out_max=1.0))
    with pytest.raises(ValueError):
        pid.update(0.0, 0.0, 0.0)
