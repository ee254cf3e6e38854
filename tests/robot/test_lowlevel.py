import math

import numpy as np
import pytest

from robot.config import RobotConfig
from robot.hal import DriveEncoder, DriveMode, SensorFrame, SteeringEncoder
from robot.lowlevel import LowLevelController, run_loops_until


def step_metrics(t, y, target):
    """rise time 10-90 % [s], overshoot [%], settling time to the 2 % band [s] (inf if never), final error."""
    t, y = np.asarray(t), np.asarray(y)
    rise = t[np.argmax(y >= 0.9 * target)] - t[np.argmax(y >= 0.1 * target)]
    overshoot = max(0.0, (y.max() - target) / target * 100.0)
    out = np.flatnonzero(np.abs(y - target) > 0.02 * abs(target))
    settle = math.inf if len(out) and out[-1] == len(t) - 1 else (t[out[-1] + 1] if len(out) else 0.0)
    return rise, overshoot, settle, abs(y[-20:].mean() - target)


def _run_step(speed_sp, steer_sp, seconds=3.0):
    from sim.backend import SimRobot
    from sim.world.robot_model import SCENE_XML_PATH

    cfg = RobotConfig()
    robot = SimRobot(SCENE_XML_PATH, cfg, np.random.default_rng(1))
    ll = LowLevelController(cfg)
    ts, v, d = [], [], []
    while robot.clock() < seconds:
        robot.sleep_until(ll.next_update_time())
        now = robot.clock()
        robot.send(ll.update(robot.read(), speed_sp, steer_sp, now))
        gt = robot.ground_truth()
        ts.append(now)
        v.append(gt.speed)
        d.append(gt.steer)
    robot.close()
    return ts, v, d


def test_speed_step_settles_with_default_gains():
    ts, v, _ = _run_step(1.5, 0.0)
    rise, over, settle, err = step_metrics(ts, v, 1.5)
    assert 0.05 < rise < 1.0
    assert over < 10.0
    assert settle < 2.0
    assert err < 0.01


def test_steering_step_settles_with_default_gains():
    target = math.radians(20.0)
    ts, _, d = _run_step(0.0, target)
    rise, over, settle, err = step_metrics(ts, d, target)
    assert 0.02 < rise < 1.0
    assert over < 10.0
    assert settle < 1.5
    assert err < math.radians(0.3)


def _frame(t, rpm=None, angle=None):
    return SensorFrame(
        stamp=t,
        drive=None if rpm is None else DriveEncoder(stamp=t, position_counts=0, rpm=rpm),
        steering=None if angle is None else SteeringEncoder(stamp=t, angle=angle),
    )


def test_loops_run_at_their_rates_and_hold_between():
    cfg = RobotConfig()
    ll = LowLevelController(cfg)
    cmd0 = ll.update(_frame(0.0, rpm=0.0, angle=0.0), 0.1, 0.02, 0.0)
    assert cmd0.drive_mode is DriveMode.CURRENT and cmd0.drive_value > 0 and cmd0.steering_pwm > 0
    # 2 ms later neither loop is due (speed 100 Hz, steering 250 Hz): outputs held, even with new data
    cmd1 = ll.update(_frame(0.002, rpm=500.0, angle=0.1), 0.1, 0.02, 0.002)
    assert (cmd1.drive_value, cmd1.steering_pwm) == (cmd0.drive_value, cmd0.steering_pwm)
    cmd2 = ll.update(_frame(0.004, angle=0.01), 0.1, 0.02, 0.004)  # steering due, speed not
    assert cmd2.drive_value == cmd0.drive_value and cmd2.steering_pwm != cmd0.steering_pwm
    assert ll.next_update_time() == pytest.approx(0.008)
    cmd3 = ll.update(_frame(0.010), 0.1, 0.02, 0.010)
    assert cmd3.drive_value != cmd0.drive_value
    # measured speed from rpm: 500 rpm motor / 22 * 2 pi r / 60
    assert ll.speed == pytest.approx(500.0 / 22.0 * 2 * math.pi * 0.23 / 60.0)


def test_no_output_without_measurements_and_setpoints_clamped():
    cfg = RobotConfig()
    ll = LowLevelController(cfg)
    cmd = ll.update(SensorFrame(stamp=0.0), 1.0, 0.3, 0.0)
    assert cmd.drive_value == 0.0 and cmd.steering_pwm == 0.0
    ll2 = LowLevelController(cfg)
    big = ll2.update(_frame(0.0, rpm=0.0, angle=cfg.geometry.max_steer), 0.0, 10.0, 0.0)
    assert big.steering_pwm == pytest.approx(0.0, abs=1e-12)  # 10 rad clamped to max_steer = measured


class _FakeRobot:
    """A HAL robot whose clock moves only when told to sleep; it records what it is sent."""

    def __init__(self):
        self.t = 0.0
        self.sent = []

    def clock(self):
        return self.t

    def sleep_until(self, t):
        self.t = max(self.t, t)

    def read(self):
        return _frame(self.t, rpm=0.0, angle=0.0)

    def send(self, cmd):
        self.sent.append((self.t, cmd))


def test_run_loops_until_runs_each_due_update_up_to_the_end_time():
    cfg = RobotConfig()  # speed loop 100 Hz, steering 250 Hz: due at 0, 4, 8, 10, 12, 16, 20 ms
    ll = LowLevelController(cfg)
    robot = _FakeRobot()
    seen = []
    last = run_loops_until(robot, ll, 0.02, 0.5, 0.1, on_frame=lambda f: seen.append(f.stamp))
    stamps = [t for t, _ in robot.sent]
    assert stamps == pytest.approx([0.0, 0.004, 0.008, 0.01, 0.012, 0.016, 0.02])
    assert seen == stamps and last is robot.sent[-1][1]
    assert run_loops_until(robot, ll, 0.021, 0.5, 0.1) is None  # nothing due before 0.021 s
    assert len(robot.sent) == 7
