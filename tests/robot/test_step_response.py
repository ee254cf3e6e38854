"""Step-response figures against python-control's step_info (reference) on the same recorded responses."""

import math

import numpy as np
import pytest

from robot.step_response import effort, step_metrics, tracking_rmse

control = pytest.importorskip("control")


def _second_order(zeta: float, wn: float, dt: float = 0.002, t_end: float = 4.0):
    sys = control.tf([wn**2], [1.0, 2 * zeta * wn, wn**2])
    t = np.arange(0.0, t_end, dt)
    resp = control.step_response(sys, T=t)
    return np.asarray(resp.time), np.asarray(resp.outputs).ravel()


def _close(a: float, b: float, rel: float = 0.01) -> bool:
    return abs(a - b) <= rel * max(abs(b), 1e-9)


@pytest.mark.parametrize("zeta,wn", [(0.3, 8.0), (0.7, 12.0), (1.2, 6.0)])
def test_matches_step_info_on_second_order(zeta, wn):
    t, y = _second_order(zeta, wn)
    ref = control.step_info(y, T=t, yfinal=y[-1])
    m = step_metrics(t, y, setpoint=1.0, y0=0.0, y_final=float(y[-1]))
    assert _close(m.rise_time, ref["RiseTime"])
    assert _close(m.settling_time, ref["SettlingTime"])
    if ref["Overshoot"] > 0.01:
        assert _close(m.overshoot, ref["Overshoot"])
    else:
        assert m.overshoot < 0.01
    assert _close(m.peak_time, ref["PeakTime"])


def test_matches_on_noisy_quantised_recording_from_offset():
    rng = np.random.default_rng(3)
    t, y = _second_order(0.5, 10.0)
    rec = np.round((y * 0.35 + rng.normal(0, 0.0005, y.shape)) / 0.0015) * 0.0015  # 20° step, 12-bit encoder
    offset = 0.1
    yfin = float(np.mean(rec[-100:]))
    ref = control.step_info(rec, T=t, yfinal=yfin)
    m = step_metrics(t, rec + offset, setpoint=0.35 + offset, y0=offset, y_final=yfin + offset)
    assert _close(m.rise_time, ref["RiseTime"])
    assert _close(m.settling_time, ref["SettlingTime"])
    assert _close(m.overshoot, ref["Overshoot"])
    assert m.steady_state_error == pytest.approx(0.35 - yfin, abs=1e-9)


def test_negative_step_and_unsettled():
    t, y = _second_order(0.7, 12.0)
    m_up = step_metrics(t, 2.0 - 1.5 * y, setpoint=0.5)
    ref = control.step_info(y, T=t)
    assert _close(m_up.rise_time, ref["RiseTime"], 0.02)  # default final value = mean of the tail
    # an oscillation that never settles
    tt = np.linspace(0, 2, 500)
    osc = 1 - np.cos(20 * tt)
    assert math.isnan(step_metrics(tt, osc, 1.0, y_final=1.0).settling_time)


def test_rmse_and_effort():
    assert tracking_rmse(np.ones(4), np.array([1.0, 1.0, 0.0, 2.0])) == pytest.approx(math.sqrt(0.5))
    assert effort(np.zeros(10), 1.0) == 0.0
    assert effort(np.array([1.0, -1.0] * 5), 1.0) > effort(np.ones(10), 1.0)
    with pytest.raises(ValueError):
        tracking_rmse(np.ones(3), np.ones(4))
