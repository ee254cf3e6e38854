import math

import numpy as np
import pytest

from robot.kinematics import BicycleInput, BicycleParams, BicycleState, step
from robot.patrol import PatrolConfig, PatrolDriver

P = BicycleParams()
ROUTE = np.array([[0, 0], [20, 0], [20, 10], [0, 10]], float)


def run(driver, dt=0.02, t_max=300.0, speed_tau=0.3):
    st = BicycleState(*driver.start_pose().as_array(), 0.0)
    log = []
    for k in range(int(t_max / dt)):
        sp = driver.update(st.pose, st.v)
        v = st.v + (sp.speed - st.v) * dt / speed_tau  # first-order speed loop
        st = step(st, BicycleInput(steer=sp.steer, v=v), dt, P)
        pr = driver.progress()
        log.append((k * dt, st.x, st.y, st.v, sp.speed, pr.lap, pr.fraction, pr.cross_track))
        if driver.done and abs(st.v) < 1e-3:
            break
    return st, np.array(log)


def test_two_laps_stop_at_goal_and_report_progress():
    d = PatrolDriver(ROUTE, PatrolConfig(laps=2))
    lap_len = d.lap_length
    assert d.path.length == pytest.approx(2 * lap_len)
    assert lap_len < 60.0 and lap_len > 50.0  # 60 m square minus the filleted corners
    st, log = run(d)
    assert d.done
    assert math.hypot(st.x, st.y) < 0.5  # stopped back at the start
    assert set(log[:, 5].astype(int)) == {0, 1}
    assert np.all(np.diff(log[:, 6]) >= -1e-12) and log[-1, 6] > 0.99
    assert np.sqrt(np.mean(log[:, 7] ** 2)) < 0.05
    assert d.progress().distance == pytest.approx(d.path.length, abs=0.35)


def test_slower_in_turns():
    cfg = PatrolConfig(laps=1)
    d = PatrolDriver(ROUTE, cfg)
    _, log = run(d)
    corner = np.hypot(log[:, 1] - 20, log[:, 2] - 0) < 2.0
    straight = (log[:, 1] > 8) & (log[:, 1] < 12) & (np.abs(log[:, 2]) < 0.3)
    v_turn = math.sqrt(cfg.follower.a_lat_max * cfg.follower.corner_radius)
    assert log[corner, 4].min() <= v_turn * 1.01
    assert log[straight, 4].max() == pytest.approx(cfg.follower.v_max)


def test_open_route_and_bad_route():
    d = PatrolDriver(ROUTE, PatrolConfig(loop=False))
    assert d.path.length == pytest.approx(50.0 - 2 * (2 - math.pi / 2) * 2.5, abs=0.05)
    st, _ = run(d)
    assert d.done and math.hypot(st.x - 0, st.y - 10) < 0.5
    assert d.update(st.pose, 0.0).speed == 0.0
    with pytest.raises(ValueError):
        PatrolDriver(np.zeros((1, 2)))
    with pytest.raises(ValueError):
        PatrolDriver(ROUTE, PatrolConfig(loop=False, laps=2))
