"""The MuJoCo model speeds up and brakes as robot.longitudinal says, and the shipped speed loop brakes
without locking the rear wheels (a locked wheel's encoder no longer measures the robot's speed)."""

import math

import numpy as np
import pytest

from robot.config import RobotConfig
from robot.hal import ActuatorCommand, DriveMode
from robot.longitudinal import longitudinal_limits
from sim.backend import SimRobot
from sim.tune.trials import _test_config, evaluate, plan_for
from sim.world.robot_model import PHYSICS_DT, flat_scene_spec

CFG = _test_config(RobotConfig())
LIM = longitudinal_limits(CFG)


@pytest.fixture(scope="module")
def model():
    return flat_scene_spec(CFG, PHYSICS_DT).compile()


def _open_loop(model, phases):
    """(mode, value, seconds) phases at 200 Hz; rows (t, true speed, wheel-rim speed) [s, m/s]."""
    r = SimRobot(model, CFG, np.random.default_rng(0), physics_dt=PHYSICS_DT)
    rim = CFG.geometry.tire_radius / CFG.drive.gear_ratio
    t, out = r.clock(), []
    for mode, value, seconds in phases:
        t_end = t + seconds
        while t < t_end - 1e-9:
            r.send(ActuatorCommand(t, mode, value, 0.0))
            t += 0.005
            r.sleep_until(t)
            out.append((t, r.ground_truth().speed, r.motor_speed() * rim))
    r.close()
    return np.array(out)


def _slope(rows, lo, hi):
    m = (rows[:, 1] > lo) & (rows[:, 1] < hi)
    return float(np.polyfit(rows[m, 0], rows[m, 1], 1)[0])


CRUISE_RPM = 1.8 / (2 * math.pi * CFG.geometry.tire_radius) * 60.0 * CFG.drive.gear_ratio


def test_full_current_acceleration(model):
    rows = _open_loop(model, [(DriveMode.CURRENT, CFG.drive.max_current_a, 0.5)])
    assert _slope(rows, 0.3, 1.5) == pytest.approx(LIM.accel, rel=0.05)


@pytest.mark.parametrize("amps", [20.0, 27.0])
def test_braking_below_the_lock_current(model, amps):
    rows = _open_loop(model, [(DriveMode.RPM, CRUISE_RPM, 2.5), (DriveMode.CURRENT, -amps, 0.3)])
    braking = rows[rows[:, 0] > 2.5]
    assert -_slope(braking, 0.6, 1.6) == pytest.approx(
        longitudinal_limits(CFG, brake_current=amps).decel, rel=0.05
    )
    assert np.max(braking[:, 1] - braking[:, 2]) < 0.05  # the wheels roll


def test_braking_above_the_lock_current_locks_the_wheels(model):
    rows = _open_loop(
        model, [(DriveMode.RPM, CRUISE_RPM, 2.5), (DriveMode.CURRENT, -1.25 * LIM.lock_current, 0.3)]
    )
    braking = rows[rows[:, 0] > 2.5]
    assert np.max(braking[:, 1] - braking[:, 2]) > 0.5  # the wheels stop while the robot slides on
    assert (
        0.8 * LIM.decel_traction < -_slope(braking, 0.6, 1.6) < 1.05 * LIM.decel_traction
    )  # and stops no sooner


def test_speed_loop_tracks_raw_steps_without_locking_and_near_the_floor():
    plan = plan_for("speed", short=True, raw_steps=True)
    sc, trace = evaluate(CFG, "speed", CFG.control.speed, plan)
    assert not sc.failed and sc.rmse_floor > 0.04  # the drive, not the gains, sets most of it
    assert sc.rmse_floor <= sc.rmse <= 1.15 * sc.rmse_floor
    # with the braking limit raised to the motor's 40 A the rear wheels lock on the down-steps
    loose = CFG.control.speed.model_copy(update={"out_min": -CFG.drive.max_current_a})
    sc40, trace40 = evaluate(CFG, "speed", loose, plan)
    assert (
        _fastest_drop(trace40) > 1.5 * LIM.decel_traction
    )  # the measured "speed" drops faster than the robot can
    assert _fastest_drop(trace) < 1.2 * LIM.decel_traction
    assert sc.rmse_floor > sc40.rmse_floor  # 27 A brakes less hard than the tyres could


def _fastest_drop(trace, window=0.05):
    """Steepest fall [m/s²] of the measured speed over ``window`` [s]."""
    t = np.arange(trace.t[0], trace.t[-1], 0.01)
    y = np.interp(t, trace.t, trace.y)
    k = int(round(window / 0.01))
    return float(np.max(y[:-k] - y[k:]) / window)
