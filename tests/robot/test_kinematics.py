import math

import numpy as np
import pytest

from robot.config import RobotConfig
from robot.kinematics import (
    BicycleInput,
    BicycleParams,
    BicycleState,
    curvature_from_steer,
    jacobians,
    min_turning_radius,
    min_turning_radius_midpoint,
    rpm_from_speed,
    speed_from_rpm,
    steer_from_curvature,
    step,
    yaw_rate,
)

P = BicycleParams.from_config(RobotConfig())


def test_thesis_turning_radius():
    assert min_turning_radius(P.wheelbase, P.max_steer) == pytest.approx(1.214, abs=1e-3)
    assert min_turning_radius_midpoint(P.wheelbase, P.max_steer) == pytest.approx(1.29, abs=5e-3)


def test_curvature_round_trip():
    for d in np.linspace(-0.6, 0.6, 13):
        assert steer_from_curvature(curvature_from_steer(d, 0.85), 0.85) == pytest.approx(d)
    assert yaw_rate(2.0, 0.3, 0.85) == pytest.approx(2.0 * math.tan(0.3) / 0.85)


def test_motor_rpm_and_speed_golden_and_round_trip():
    # 660 motor rpm through 22:1 is half a wheel turn a second: half the circumference of a 0.23 m tyre
    assert speed_from_rpm(660.0, 22.0, 0.23) == pytest.approx(0.23 * math.pi, rel=1e-12)
    assert rpm_from_speed(0.23 * math.pi, 22.0, 0.23) == pytest.approx(660.0, rel=1e-12)
    assert speed_from_rpm(-660.0, 22.0, 0.23) == pytest.approx(-0.23 * math.pi, rel=1e-12)
    for v in np.linspace(-3.0, 6.0, 10):
        assert speed_from_rpm(rpm_from_speed(v, 14.5, 0.3), 14.5, 0.3) == pytest.approx(v, abs=1e-12)


def test_straight_and_full_circle():
    s = BicycleState(1.0, 2.0, math.pi / 4)
    s1 = step(s, BicycleInput(steer=0.0, v=2.0), 0.5, P)
    assert (s1.x, s1.y) == pytest.approx((1.0 + math.sqrt(0.5), 2.0 + math.sqrt(0.5)))
    steer = 0.2
    R = 1.0 / curvature_from_steer(steer, P.wheelbase)
    st = BicycleState()
    n = 1000
    T = 2 * math.pi * R / 1.5
    for _ in range(n):
        st = step(st, BicycleInput(steer=steer, v=1.5), T / n, P)
    assert (st.x, st.y, st.yaw) == pytest.approx((0.0, 0.0, 0.0), abs=1e-6)
    # quarter circle: centre at (0, R)
    q = step(BicycleState(), BicycleInput(steer=steer, v=1.0), (math.pi / 2) * R, P)
    assert (q.x, q.y) == pytest.approx((R, R), abs=1e-9)


def test_steer_limit_and_accel_input():
    a = step(BicycleState(), BicycleInput(steer=1.5, v=1.0), 0.1, P)
    b = step(BicycleState(), BicycleInput(steer=P.max_steer, v=1.0), 0.1, P)
    assert a == b
    st = BicycleState(v=1.0)
    st = step(st, BicycleInput(steer=0.0, accel=2.0), 0.5, P)
    assert st.v == pytest.approx(2.0)
    assert st.x == pytest.approx(0.75)  # 1.0*0.5 + 0.5*2*0.25
    with pytest.raises(ValueError):
        BicycleInput(steer=0.0)
    with pytest.raises(ValueError):
        BicycleInput(steer=0.0, v=1.0, accel=1.0)


def test_jacobians_match_finite_differences():
    dt = 0.01
    s0 = np.array([1.0, -2.0, 0.7, 1.3])
    u0 = np.array([0.4, 0.25])

    def f(s, u):
        x, y, psi, v = s
        a, d = u
        return np.array(
            [
                x + v * math.cos(psi) * dt,
                y + v * math.sin(psi) * dt,
                psi + v * math.tan(d) / P.wheelbase * dt,
                v + a * dt,
            ]
        )

    F, G = jacobians(BicycleState(*s0), u0[0], u0[1], dt, P)
    eps = 1e-6
    Fn = np.column_stack([(f(s0 + eps * e, u0) - f(s0 - eps * e, u0)) / (2 * eps) for e in np.eye(4)])
    Gn = np.column_stack([(f(s0, u0 + eps * e) - f(s0, u0 - eps * e)) / (2 * eps) for e in np.eye(2)])
    np.testing.assert_allclose(F, Fn, atol=1e-7)
    np.testing.assert_allclose(G, Gn, atol=1e-7)
