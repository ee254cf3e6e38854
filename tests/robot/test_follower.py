import math

import numpy as np
import pytest

from perception.geometry import Pose2
from robot.follower import (
    FollowerConfig,
    Path,
    cross_track_error,
    fillet_corners,
    make_follower,
    speed_profile,
)
from robot.kinematics import BicycleInput, BicycleParams, BicycleState, step

P = BicycleParams()


def drive(path, cfg, state, T, v=1.5, dt=0.02, steer_tau=0.1):
    """Kinematic closed loop with a first-order steering lag (tau [s])."""
    f = make_follower(cfg, P.wheelbase, P.max_steer)
    s, d, ct = None, 0.0, []
    for _ in range(int(T / dt)):
        cmd = f.steer(state.pose, v, path, s)
        s = cmd.s
        d += (cmd.steer - d) * dt / steer_tau
        state = step(state, BicycleInput(steer=d, v=v), dt, P)
        ct.append(cmd.cross_track)
    return np.array(ct), state


def test_path_arc_length_projection_round_trip():
    p = Path(np.array([[0, 0], [3, 0], [3, 4]], float))
    assert p.length == pytest.approx(7.0)
    for s in np.linspace(0, 7, 15):
        pr = p.project(p.point_at(s))
        assert pr.s == pytest.approx(s, abs=1e-9) and abs(pr.cross_track) < 1e-9
    pr = p.project((1.0, 0.5))
    assert pr.cross_track == pytest.approx(0.5) and pr.s == pytest.approx(1.0)
    assert p.project((4.0, 2.0)).cross_track == pytest.approx(-1.0)  # right of the upward leg
    assert p.heading_at(5.0) == pytest.approx(math.pi / 2)
    np.testing.assert_allclose(cross_track_error(p, [[1, -0.2], [2, 0.3]]), [-0.2, 0.3])


def test_projection_window_picks_the_right_pass():
    # out along y=0 and back along y=0.5: near x=2 both passes are close
    p = Path(np.array([[0, 0], [10, 0], [10, 0.5], [0, 0.5]], float))
    assert p.project((2.0, 0.3)).s > 10  # globally nearest is the return leg
    assert p.project((2.0, 0.3), s_hint=2.0, window=3.0).s == pytest.approx(2.0)


def test_fillet_radius_and_curvature():
    path = fillet_corners(np.array([[0, 0], [20, 0], [20, 20]], float), radius=3.0, ds=0.05)
    k = path.vertex_curvature
    assert np.max(k) == pytest.approx(1 / 3.0, rel=0.03)
    assert path.length == pytest.approx(40 - 2 * 3 + 3 * math.pi / 2, rel=1e-3)
    # a corner with short legs gets a smaller radius but stays tangent and continuous
    short = fillet_corners(np.array([[0, 0], [1, 0], [1, 1], [2, 1]], float), radius=3.0)
    assert np.all(np.diff(short.s) > 0) and short.length < 3.0


def test_speed_profile_limits():
    path = fillet_corners(np.array([[0, 0], [30, 0], [30, 30]], float), radius=3.0, ds=0.1)
    v = speed_profile(path, v_max=1.5, a_lat_max=0.5, accel=0.5, decel=0.8)
    assert v[0] == 0.0 and v[-1] == 0.0 and v.max() == pytest.approx(1.5)
    turn = np.abs(path.vertex_curvature) > 0.3
    assert np.all(v[turn] <= 1.001 * math.sqrt(0.5 * 3.0))  # sqrt(a_lat R), R sampled on a polyline
    a = np.diff(v**2) / (2 * np.diff(path.s))
    assert a.max() <= 0.5 + 1e-9 and a.min() >= -0.8 - 1e-9


@pytest.mark.parametrize("method", ["pure_pursuit", "stanley"])
def test_converges_on_straight_line_from_1m_offset(method):
    line = Path(np.array([[0, 0], [100, 0]], float))
    ct, st = drive(line, FollowerConfig(method=method), BicycleState(0, 1.0, 0), 15.0)
    assert abs(ct[0]) == pytest.approx(1.0)
    assert np.max(np.abs(ct[-250:])) < 0.01  # last 5 s
    assert np.max(ct) <= 1.0 + 1e-9 and np.min(ct) > -0.1  # no big overshoot
    assert abs(st.yaw) < 0.01


@pytest.mark.parametrize("method,tol", [("pure_pursuit", 0.01), ("stanley", 0.08)])
def test_holds_a_5m_circle(method, tol):
    th = np.linspace(0, 2 * np.pi * 2, 2000)
    circ = Path(np.c_[5 * np.sin(th), 5 - 5 * np.cos(th)])
    ct, st = drive(circ, FollowerConfig(method=method), BicycleState(0, 0, 0), 30.0)
    assert np.max(np.abs(ct[100:])) < tol  # Stanley tracks the front axle: rear sits sqrt(R²-L²) inside
    assert math.hypot(st.x, st.y - 5) == pytest.approx(5.0, abs=tol)


def test_pure_pursuit_steers_towards_the_path():
    line = Path(np.array([[0, 0], [100, 0]], float))
    f = make_follower(FollowerConfig(), P.wheelbase, P.max_steer)
    assert f.steer(Pose2(0, 1, 0), 1.0, line).steer < 0
    assert f.steer(Pose2(0, -1, 0), 1.0, line).steer > 0
    assert abs(f.steer(Pose2(0, -5, 0), 1.0, line).steer) <= P.max_steer
