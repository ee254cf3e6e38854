"""Fault injection: the fault specs are validated like any config, the wrapper applies each sensor fault
in its window (blackout, dropout, stuck, NaN), a late tick keeps the host away for its duration, the host
faults hit the stack's parts (pipeline, line map, set-point link), and the outcome names the first
reaction with its delay."""

import itertools
import math

import numpy as np
import pytest

from perception.geometry import Mount
from robot.config import ConfigError, validate
from robot.faults import (
    FaultConfig,
    FaultInjector,
    FaultyRobot,
    InjectedFault,
    inject_into_stack,
    outcome,
)
from robot.hal import ActuatorCommand, ImuReading, LaserScan, SensorFrame, SteeringEncoder


class FakeRobot:
    """A robot whose clock is the last sleep_until; every read has a fresh IMU reading and LiDAR scan."""

    def __init__(self) -> None:
        self.t = 0.0
        self.sent = []
        self.sleeps = []

    def clock(self) -> float:
        return self.t

    def read(self) -> SensorFrame:
        t = self.t
        r = np.full(8, 3.0 + t, dtype=np.float32)
        return SensorFrame(
            t,
            imu=ImuReading(t, (0.0, 0.0, t), (0.0, 0.0, 9.8)),
            lidar=LaserScan(t, "lidar", 0.0, 0.1, r, 0.1, 30.0, Mount()),
            steering=SteeringEncoder(t, 0.1 * t),
        )

    def send(self, cmd) -> None:
        self.sent.append(cmd)

    def sleep_until(self, t: float) -> None:
        self.sleeps.append(t)
        self.t = max(self.t, t)

    def close(self) -> None:
        pass


def faulty(*faults, seed=0):
    cfgs = [validate(FaultConfig, f, "test.toml") for f in faults]
    return FaultyRobot(FakeRobot(), FaultInjector(cfgs, np.random.default_rng(seed)))


def run(robot, n=100, dt=0.1):
    frames = []
    for k in range(n):
        frames.append(robot.read())
        robot.sleep_until((k + 1) * dt)
    return frames


@pytest.mark.parametrize(
    "data,needle",
    [
        ({"what": "blackout", "start_s": 1.0}, "needs a sensor"),
        ({"what": "command_loss", "sensor": "lidar", "start_s": 1.0}, "has no sensor"),
        ({"what": "blackout", "sensor": "radar", "start_s": 1.0}, "sensor"),
        ({"what": "nan", "sensor": "camera", "start_s": 1.0}, "camera images have no NaN"),
        ({"what": "stuck", "sensor": "lidar", "camera": "left", "start_s": 1.0}, "only for sensor"),
        ({"what": "cpu_stall", "start_s": 1.0}, "cpu_stall needs duration_s"),
        ({"what": "blackout", "sensor": "lidar", "start_s": -1.0}, "start_s"),
        ({"what": "blackout", "sensor": "lidar", "start_s": 1.0, "duration_s": math.nan}, "duration_s"),
        ({"what": "blackout", "sensor": "lidar", "start_s": "1"}, "start_s"),
        ({"what": "dropout", "sensor": "imu", "start_s": 1.0, "rate": 1.5}, "rate"),
        ({"what": "smoke", "start_s": 1.0}, "what"),
    ],
)
def test_bad_fault_specs_are_one_line_errors(data, needle):
    with pytest.raises(ConfigError) as err:
        validate(FaultConfig, data, "test.toml")
    assert needle in str(err.value) and str(err.value).startswith("test.toml: ")


def test_blackout_removes_the_readings_in_its_window_only_and_is_logged():
    robot = faulty({"what": "blackout", "sensor": "lidar", "start_s": 2.0, "duration_s": 1.0})
    frames = run(robot, 50)
    missing = [round(f.stamp, 3) for f in frames if f.lidar is None]
    assert missing == [round(2.0 + 0.1 * k, 3) for k in range(10)]
    assert all(f.imu is not None for f in frames)
    assert robot.injector.events.entries == [
        (2.0, "inject", "lidar blackout for 1 s"),
        (3.0, "inject", "lidar blackout over"),
    ]


def test_stuck_repeats_the_last_reading_before_the_fault_with_new_stamps():
    robot = faulty({"what": "stuck", "sensor": "imu", "start_s": 1.0, "duration_s": 1.0})
    frames = run(robot, 30)
    before = frames[9].imu  # t = 0.9
    stuck = [f.imu for f in frames if 1.0 - 1e-9 <= f.stamp < 2.0 - 1e-9]
    assert len(stuck) == 10 and all(r.gyro == before.gyro and r.stamp > before.stamp for r in stuck)
    assert frames[20].imu.gyro[2] == pytest.approx(2.0)  # after the window: live again


def test_nan_makes_the_values_nan_and_dropout_loses_about_its_rate():
    robot = faulty(
        {"what": "nan", "sensor": "steering", "start_s": 0.0},
        {"what": "dropout", "sensor": "lidar", "start_s": 0.0, "rate": 0.3},
        seed=5,
    )
    frames = run(robot, 1000, dt=0.01)
    assert all(math.isnan(f.steering.angle) for f in frames)
    lost = sum(f.lidar is None for f in frames) / len(frames)
    assert 0.25 < lost < 0.35
    again = [
        f.lidar is None
        for f in run(
            faulty(
                {"what": "nan", "sensor": "steering", "start_s": 0.0},
                {"what": "dropout", "sensor": "lidar", "start_s": 0.0, "rate": 0.3},
                seed=5,
            ),
            1000,
            dt=0.01,
        )
    ]
    assert again == [f.lidar is None for f in frames]  # seeded: the same readings lost


def test_a_late_tick_keeps_the_host_away_and_the_clock_never_goes_back():
    robot = faulty({"what": "cpu_stall", "start_s": 1.0, "duration_s": 0.35})
    stamps = [f.stamp for f in run(robot, 30)]
    assert all(b >= a for a, b in itertools.pairwise(stamps))
    # the tick due at 1.0 s comes 0.35 s late: 0.45 s after the one before
    assert max(b - a for a, b in itertools.pairwise(stamps)) == pytest.approx(0.45, abs=1e-9)
    assert stamps.count(pytest.approx(1.35)) == 4  # the ticks due meanwhile run when the host is back
    # logged when the host goes away, so that what the robot made of it is measured from then
    assert [tuple(e) for e in robot.injector.events.entries] == [(1.0, "inject", "cpu stall for 0.35 s")]
    assert robot.injector.onset() == pytest.approx(1.0)


def test_host_faults_hit_the_pipeline_the_line_map_and_the_set_points():
    class Part:
        config = "cfg"

        def step(self, *a):
            return "ok"

        def update(self, *a):
            return "ok"

    class Safety:
        def __init__(self):
            self.setpoints = []

        def setpoint(self, v, s, now):
            self.setpoints.append(now)

        def state(self):
            return "state"

    class Stack:
        def __init__(self):
            self.pipelines = {"left": Part()}
            self.line_map = Part()
            self.safety = Safety()

    faults = [
        validate(FaultConfig, f, "t")
        for f in (
            {"what": "perception_error", "start_s": 1.0, "duration_s": 1.0},
            {"what": "mapping_error", "start_s": 3.0, "duration_s": 1.0},
            {"what": "command_loss", "start_s": 5.0, "duration_s": 1.0},
        )
    ]
    inj = FaultInjector(faults, np.random.default_rng(0))
    stack = Stack()
    inner = stack.safety
    inject_into_stack(stack, inj)
    inj.tick(0.0)
    assert stack.pipelines["left"].step() == "ok" and stack.pipelines["left"].config == "cfg"
    inj.tick(1.5)
    with pytest.raises(InjectedFault):
        stack.pipelines["left"].step()
    assert stack.line_map.update() == "ok"
    inj.tick(3.5)
    with pytest.raises(InjectedFault):
        stack.line_map.update()
    for t in (4.9, 5.0, 5.5, 6.0):
        inj.tick(t)
        stack.safety.setpoint(1.0, 0.0, t)
    assert inner.setpoints == [4.9, 6.0] and stack.safety.state() == "state"


def test_a_failing_stage_fails_as_of_the_time_its_method_was_looked_up():
    """A pipelined stack looks a camera's ``step`` up when it takes the frame and calls it later, in its
    perception worker: the frame fails (or not) as of its own time."""

    class Part:
        def step(self, *a):
            return "ok"

    class Stack:
        def __init__(self):
            self.pipelines = {"left": Part()}

    fault = validate(FaultConfig, {"what": "perception_error", "start_s": 1.0, "duration_s": 1.0}, "t")
    inj = FaultInjector([fault], np.random.default_rng(0))
    stack = Stack()
    inject_into_stack(stack, inj)
    inj.tick(0.0)
    inj.tick(0.9)
    before = stack.pipelines["left"].step
    inj.tick(1.5)
    during = stack.pipelines["left"].step
    assert before() == "ok"  # called in the fault's window, taken before it
    inj.tick(2.5)
    with pytest.raises(InjectedFault):
        during()  # called after the fault's window, taken in it
    assert stack.pipelines["left"].step() == "ok"


def test_outcome_names_the_first_reaction_after_the_fault():
    inj = FaultInjector(
        [validate(FaultConfig, {"what": "command_loss", "start_s": 2.0}, "t")], np.random.default_rng(0)
    )
    for t in (0.0, 1.0, 2.0):
        inj.tick(t)
    log = [
        (1.0, "safety", "obstacle stop: return 1.00 m ahead"),  # before the fault: not its reaction
        (2.0, "inject", "command loss"),
        (2.5, "safety", "watchdog: no set-point for 0.500 s"),
        (3.0, "safety", "degraded: x; speed limited to 0.50 m/s"),
    ]
    out = outcome(inj, log, 10.0)
    assert out["reaction"] == "latched stop" and out["reaction_s"] == pytest.approx(0.5)
    assert out["onset_s"] == 2.0 and out["injected"] == 1 and out["degraded_s"] == pytest.approx(7.0)
    assert outcome(None, [], 1.0)["reaction"] == "none"
    reported = outcome(inj, [(2.0, "inject", "x"), (2.2, "host", "late tick: 0.2 s")], 5.0)
    assert reported["reaction"] == "reported" and reported["reason"] == "host: late tick: 0.2 s"


def test_commands_pass_through():
    robot = faulty({"what": "blackout", "sensor": "imu", "start_s": 0.0})
    robot.send(ActuatorCommand(0.0))
    assert len(robot.robot.sent) == 1 and robot.clock() == 0.0
