import dataclasses
import math

import numpy as np
import pytest

from perception.geometry import Mount
from robot.config import RobotConfig
from robot.hal import ActuatorCommand, DriveEncoder, DriveMode, LaserScan, SensorFrame, SteeringEncoder
from robot.health import Requirement
from robot.safety import SafetyConfig, SafetyLayer, scan_points_base

CFG = RobotConfig()
LIDAR = Mount(0.6, 0.0, 1.08)
DRIVE = ActuatorCommand(0.0, DriveMode.CURRENT, 20.0, 0.3)


def rpm_for(v: float) -> float:
    return v / (2 * math.pi * CFG.geometry.tire_radius) * 60.0 * CFG.drive.gear_ratio


def scan_of_boxes(boxes, stamp=0.0, mount=LIDAR):
    """Analytic 360° scan (0.5°) of axis-aligned boxes (xmin, ymin, xmax, ymax) in base_link."""
    ang = np.radians(np.arange(-180.0, 180.0, 0.5))
    o = np.array([mount.x, mount.y])
    r = np.full(len(ang), np.nan)
    d = np.column_stack((np.cos(ang + mount.yaw), np.sin(ang + mount.yaw)))
    for x0, y0, x1, y1 in boxes:
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (np.array([x0, y0]) - o) / d
            t2 = (np.array([x1, y1]) - o) / d
        tmin = np.nanmax(np.minimum(t1, t2), axis=1)
        tmax = np.nanmin(np.maximum(t1, t2), axis=1)
        hit = (tmax >= tmin) & (tmin > 0)
        r = np.where(hit & ~(r < tmin), tmin, r)
    return LaserScan(stamp, "lidar", float(ang[0]), math.radians(0.5), r.astype(np.float32), 0.1, 30.0, mount)


def frame(t, v=0.0, boxes=None, estop=False, steering=True):
    return SensorFrame(
        stamp=t,
        drive=DriveEncoder(t, 0, rpm_for(v)),
        steering=SteeringEncoder(t, 0.0) if steering else None,
        lidar=scan_of_boxes(boxes, t) if boxes is not None else None,
        estop_pressed=estop,
    )


def test_scan_points_in_base_link():
    s = scan_of_boxes([(3.0, -1.0, 4.0, 1.0)])
    pts = scan_points_base(s)
    assert np.all(np.abs(pts[:, 0] - 3.0) < 1e-6) and len(pts) > 10
    yawed = scan_of_boxes([(3.0, -1.0, 4.0, 1.0)], mount=Mount(0.6, 0.0, 1.08, yaw=math.pi))
    np.testing.assert_allclose(np.sort(scan_points_base(yawed)[:, 1]), np.sort(pts[:, 1]), atol=1e-6)


def test_watchdog_brakes_within_timeout_and_latches():
    safety = SafetyLayer(CFG)
    safety.setpoint(1.5, 0.1, 0.0)
    dt, t, tripped = 0.01, 0.0, None
    while t < 1.0:
        sp = safety.update(frame(t, 1.5), t)
        cmd = safety.filter(ActuatorCommand(t, DriveMode.CURRENT, 20.0, 0.3))
        if tripped is None and cmd.drive_mode is DriveMode.BRAKE:
            tripped = t
            assert sp.speed == 0.0 and sp.state.watchdog
            assert cmd.drive_value == -CFG.control.speed.out_min and cmd.steering_pwm == 0.3 and not cmd.estop
        t = round(t + dt, 6)
    assert tripped is not None and tripped <= CFG.control.watchdog_timeout + 1e-9
    assert tripped >= CFG.control.watchdog_timeout - dt
    safety.setpoint(1.0, 0.0, t)  # a late command does not release the latch
    assert safety.update(frame(t), t).speed == 0.0
    assert safety.reset(t)
    safety.setpoint(1.0, 0.0, t)
    assert safety.update(frame(t), t).speed == 1.0
    assert any("watchdog" in cause for _, _, cause in safety.log.entries)


def test_estop_cuts_drive_in_the_same_tick_and_needs_reset():
    safety = SafetyLayer(CFG)
    safety.setpoint(1.0, 0.0, 0.0)
    safety.update(frame(0.0, 1.0), 0.0)
    assert safety.filter(DRIVE) == DRIVE
    safety.setpoint(1.0, 0.0, 0.01)
    sp = safety.update(frame(0.01, 1.0, estop=True), 0.01)
    cmd = safety.filter(ActuatorCommand(0.01, DriveMode.CURRENT, 20.0, 0.3))
    assert sp.speed == 0.0 and cmd.estop and cmd.drive_value == 0.0 and cmd.steering_pwm == 0.0
    assert not safety.reset(0.02)  # still pressed
    safety.update(frame(0.03), 0.03)  # released, still latched
    safety.setpoint(1.0, 0.0, 0.03)
    assert safety.filter(DRIVE).estop
    assert safety.reset(0.04)
    safety.setpoint(1.0, 0.0, 0.04)
    safety.update(frame(0.04), 0.04)
    assert safety.filter(DRIVE) == DRIVE
    # the software e-stop call does the same
    safety.estop(0.05, "operator")
    assert safety.filter(DRIVE).estop
    stamps = [e[0] for e in safety.log.entries]
    assert stamps == sorted(stamps) and stamps[0] == pytest.approx(0.01)


def test_estop_category_1_brakes_then_opens_the_relays():
    safety = SafetyLayer(CFG, SafetyConfig(estop_category=1, estop_brake_time=2.0))
    safety.setpoint(1.5, 0.1, 0.0)
    safety.update(frame(0.0, 1.5), 0.0)
    assert safety.filter(DRIVE) == DRIVE
    safety.setpoint(1.5, 0.1, 0.01)
    sp = safety.update(frame(0.01, 1.5, estop=True), 0.01)
    cmd = safety.filter(ActuatorCommand(0.01, DriveMode.CURRENT, 20.0, 0.3))
    # the same tick: no more drive, braking at the speed loop's limit, steering still held, relays closed
    assert (
        sp.speed == 0.0
        and cmd.drive_mode is DriveMode.BRAKE
        and cmd.drive_value == -CFG.control.speed.out_min
    )
    assert cmd.steering_pwm == 0.3 and not cmd.estop and not sp.state.relays_open
    assert sp.state.summary().startswith("estop(braking)")
    t, v = 0.01, 1.5
    while v > 0.0:  # slowing down at 3 m/s²: the relays open once below estop_stop_speed
        t, v = round(t + 0.01, 6), max(0.0, v - 0.03)
        st = safety.update(frame(t, v), t).state
        if st.relays_open:
            break
    assert st.relays_open and abs(v) < 0.05 and safety.filter(DRIVE).estop
    assert any("relays open" in c and "stopped" in c for _, _, c in safety.log.entries)
    assert safety.reset(t + 0.01) and not safety.update(frame(t + 0.01), t + 0.01).state.relays_open
    # an encoder that keeps reporting speed (a locked or lost reading) cannot hold the relays closed
    safety.estop(1.0, "operator")
    assert safety.filter(DRIVE).drive_mode is DriveMode.BRAKE
    assert not safety.update(frame(2.9, 1.5), 2.9).state.relays_open
    assert safety.update(frame(3.0, 1.5), 3.0).state.relays_open and safety.filter(DRIVE).estop
    assert any("brake time over" in c for _, _, c in safety.log.entries)
    with pytest.raises(ValueError):
        SafetyConfig(estop_category=2)


def test_speed_and_steer_limits():
    safety = SafetyLayer(CFG)
    safety.setpoint(5.0, 1.0, 0.0)
    sp = safety.update(frame(0.0), 0.0)
    assert sp.speed == CFG.control.max_speed and sp.steer == pytest.approx(CFG.geometry.max_steer)
    assert sp.state.speed_limited and "speed limit" in safety.log.entries[0][2]
    safety.setpoint(1.0, 0.0, 0.01)
    sp = safety.update(frame(0.01, v=CFG.control.max_speed + 1.0), 0.01)
    assert sp.state.overspeed and safety.filter(DRIVE).drive_mode is DriveMode.BRAKE


def test_sensor_timeout_latches():
    safety = SafetyLayer(CFG)
    t = 0.0
    for k in range(100):
        t = k * 0.01
        safety.setpoint(1.0, 0.0, t)
        sp = safety.update(frame(t, 1.0, steering=k < 10), t)
    assert sp.state.sensor_timeout and sp.speed == 0.0
    assert safety.filter(DRIVE).steering_pwm == 0.0


def closed_loop(safety, boxes_at, t_end, v_cruise=1.5, dt=0.01, decel=2.0, accel=1.0):
    """Point-mass robot along +x; boxes_at(t, x) gives obstacle boxes in map (x only, y in base)."""
    x, v, t, k = 0.0, 0.0, 0.0, 0
    trace = []
    while t < t_end:
        # the LiDAR runs at 10 Hz, the loop at 100 Hz
        boxes = [(b[0] - x, b[1], b[2] - x, b[3]) for b in boxes_at(t)] if k % 10 == 0 else None
        k += 1
        safety.setpoint(v_cruise, 0.0, t)
        sp = safety.update(frame(t, v, boxes), t)
        cmd = safety.filter(ActuatorCommand(t, DriveMode.CURRENT, 10.0, 0.0))
        if cmd.drive_mode is DriveMode.BRAKE:
            v = max(0.0, v - decel * dt)
        else:
            v = min(sp.speed, v + accel * dt) if v < sp.speed else max(sp.speed, v - decel * dt)
        x += v * dt
        t = round(t + dt, 6)
        trace.append((t, x, v, sp.state.obstacle))
    return np.array(trace)


def test_obstacle_stops_before_contact_and_clearing_resumes():
    safety = SafetyLayer(CFG)
    box = (12.0, -0.5, 12.6, 0.5)
    tr = closed_loop(safety, lambda t: [box] if t < 20.0 else [], 30.0)
    front = safety.front
    stopped = tr[(tr[:, 0] > 15) & (tr[:, 0] < 20)]
    assert np.all(stopped[:, 2] == 0.0) and np.all(stopped[:, 3])
    gap = box[0] - (stopped[-1, 1] + front)
    assert 0.0 < gap < 2.0  # stopped before contact, not absurdly early
    assert tr[-1, 2] == pytest.approx(1.5) and tr[-1, 1] > box[2]  # resumed and drove on
    causes = [c for _, _, c in safety.log.entries]
    assert any(c.startswith("obstacle stop") for c in causes) and any(
        c.startswith("obstacle cleared") for c in causes
    )


def test_obstacle_outside_corridor_is_ignored():
    safety = SafetyLayer(CFG)
    # a parked car beside the path
    tr = closed_loop(safety, lambda t: [(5.0, 1.0, 9.0, 2.8)], 10.0)
    assert not tr[:, 3].any() and tr[-1, 2] == pytest.approx(1.5)
    # straight ahead, but the robot is turning hard left along its set-point arc
    s2 = SafetyLayer(CFG)
    s2.setpoint(1.0, CFG.geometry.max_steer, 0.0)
    assert not s2.update(frame(0.0, 1.0, [(1.9, -0.5, 2.3, 0.5)]), 0.0).state.obstacle
    s3 = SafetyLayer(CFG)
    s3.setpoint(1.0, 0.0, 0.0)
    assert s3.update(frame(0.0, 1.0, [(1.9, -0.5, 2.3, 0.5)]), 0.0).state.obstacle
    # the same box with an explicit path ahead bending away
    s4 = SafetyLayer(CFG, SafetyConfig())
    s4.setpoint(1.0, 0.0, 0.0)
    bend = np.array([[0, 0], [1.0, 0], [1.5, 1.5], [1.5, 5.0]])
    assert not s4.update(frame(0.0, 1.0, [(1.9, -0.5, 2.3, 0.5)]), 0.0, path_ahead=bend).state.obstacle


# --------------------------------------------------------------------------------------------- faults
WALL = [(20.0, -10.0, 20.5, 10.0)]  # far ahead: a LiDAR that sees something, nothing in the way
NEEDS = (
    Requirement("drive", "the speed loop", "latch", 0.5),
    Requirement("steering", "the steering loop", "latch", 0.5),
    Requirement("lidar", "the obstacle stop", "stop", 0.3, from_start=True),
    Requirement("imu", "the EKF's yaw rate", "degrade"),
)


def tick(safety, t, v=1.0, lidar=True, steering=True, drive=True, pwm=0.3):
    """One tick with live readings (scan ranges with noise, drive counts advancing, as real sensors give:
    readings that repeat bit for bit while moving are frozen)."""
    f = frame(t, v, WALL if lidar else None, steering=steering)
    noise = np.random.default_rng(round(t * 1000)).normal(0.0, 0.01, 720).astype(np.float32)
    f = dataclasses.replace(
        f,
        drive=DriveEncoder(t, round(t * 1000), rpm_for(v) if drive else math.nan),
        lidar=None if f.lidar is None else dataclasses.replace(f.lidar, ranges=f.lidar.ranges + noise),
    )
    safety.setpoint(1.0, 0.0, t)
    sp = safety.update(safety.screen(f, t), t)
    return sp, safety.filter(ActuatorCommand(t, DriveMode.CURRENT, 20.0, pwm))


def test_a_lost_obstacle_sensor_stops_the_robot_until_it_is_back():
    safety = SafetyLayer(CFG, SafetyConfig(), requirements=NEEDS)
    t, trip, back = 0.0, None, None
    while t < 3.0:
        blind = 1.0 <= t < 2.0  # the LiDAR silent for 1 s
        sp, cmd = tick(safety, t, lidar=not blind and round(t * 100) % 10 == 0)
        if blind and trip is None and cmd.drive_mode is DriveMode.BRAKE:
            trip = t
            assert sp.speed == 0.0 and sp.state.sensor_lost and not sp.state.latched
        if t >= 2.0 and back is None and cmd.drive_mode is DriveMode.CURRENT:
            back = t
        t = round(t + 0.01, 6)
    last_scan = 0.9
    assert trip is not None and trip - last_scan == pytest.approx(0.3, abs=0.011)  # lidar_timeout
    assert back == pytest.approx(2.0)  # the next scan lets it drive on
    causes = [c for _, src, c in safety.log.entries if src == "safety"]
    assert (
        causes[0].startswith("stop: lidar (the obstacle stop) lost") and causes[1] == "resuming: lidar back"
    )


def test_an_encoder_with_unusable_readings_latches_a_stop():
    safety = SafetyLayer(CFG, SafetyConfig(), requirements=NEEDS)
    t, trip = 0.0, None
    while t < 2.0:
        sp, cmd = tick(safety, t, drive=t < 0.5)  # NaN rpm from 0.5 s: dropped, so the encoder is silent
        if trip is None and sp.state.sensor_timeout:
            trip = t
        t = round(t + 0.01, 6)
    assert trip == pytest.approx(0.49 + 0.5, abs=0.011) and sp.state.latched
    assert cmd.drive_mode is DriveMode.BRAKE and cmd.steering_pwm == 0.0
    assert any(src == "drive" and c.startswith("lost:") for _, src, c in safety.log.entries)


def test_a_steering_that_does_not_respond_latches_a_stop():
    safety = SafetyLayer(CFG, SafetyConfig(steer_check_time=0.3), requirements=NEEDS)
    t, trip = 0.0, None
    while t < 1.0:
        sp, _ = tick(safety, t, pwm=1.0 if t >= 0.2 else 0.3)  # full PWM, the angle reading never moves
        if trip is None and sp.state.sensor_timeout:
            trip = t
        t = round(t + 0.01, 6)
    assert trip == pytest.approx(0.2 + 0.01 + 0.3, abs=0.011)
    assert any("steering not responding" in c for _, _, c in safety.log.entries)


def test_the_degraded_mode_limits_the_speed_with_its_reasons_and_holds():
    p = SafetyConfig(degraded_speed=0.5, degraded_hold=1.0)
    safety = SafetyLayer(CFG, p, requirements=NEEDS, degraded={"obstacle stop": "no LiDAR fitted"})
    sp, _ = tick(safety, 0.0)
    assert sp.speed == 0.5 and sp.state.degraded == ("no LiDAR fitted",)
    safety.degrade("perception", 0.1, "RuntimeError: boom")
    sp, _ = tick(safety, 0.1)
    assert sp.state.degraded == ("no LiDAR fitted", "RuntimeError: boom")
    safety2 = SafetyLayer(CFG, p, requirements=NEEDS)
    speeds = []
    for k in range(400):
        t = k * 0.01
        if k == 100:
            safety2.degrade("perception", t, "RuntimeError: boom")
        if k == 150:
            safety2.recover("perception", t)
        speeds.append(tick(safety2, t)[0].speed)
    # held degraded_hold (1 s) after the last tick with a cause (1.49 s)
    assert speeds[99] == 1.0 and speeds[100] == 0.5 and speeds[248] == 0.5 and speeds[249] == 1.0
    causes = [(round(t, 2), src, c) for t, src, c in safety2.log.entries]
    assert causes == [
        (1.0, "perception", "failing: RuntimeError: boom"),
        (1.0, "safety", "degraded: RuntimeError: boom; speed limited to 0.50 m/s"),
        (1.5, "perception", "working again"),
        (2.49, "safety", "degraded mode over: speed limit lifted"),
    ]


def test_a_late_tick_is_logged():
    safety = SafetyLayer(CFG)
    for t in (0.0, 0.01, 0.02, 0.5, 0.51):
        safety.update(frame(t), t)
    assert [(round(t, 2), c) for t, _, c in safety.log.entries] == [
        (0.5, "late tick: 0.480 s after the one before")
    ]


def test_the_stack_relies_on_the_sensors_it_uses():
    from robot.stack import StackConfig, requirements

    reqs, degraded = requirements(CFG, StackConfig(), slam=True, lrf_used=True, cameras=("left", "right"))
    by = {r.sensor: r for r in reqs}
    assert by["lidar"].on_loss == "stop" and by["lidar"].from_start
    assert by["drive"].on_loss == by["steering"].on_loss == "latch"
    assert by["gnss"].on_loss == "log"  # SLAM gives the pose: GNSS is not fused
    assert by["camera:left"].on_loss == "degrade" and not degraded
    no_lidar = CFG.model_copy(
        update={
            "sensors": CFG.sensors.model_copy(
                update={"lidar": CFG.sensors.lidar.model_copy(update={"enabled": False})}
            )
        }
    )
    reqs, degraded = requirements(no_lidar, StackConfig(), slam=False, lrf_used=False, cameras=())
    assert "lidar" not in {r.sensor for r in reqs} and "obstacle stop" in degraded
    assert {r.sensor: r for r in reqs}["gnss"].on_loss == "degrade"


def test_a_tick_later_than_the_command_watchdog_brakes_and_latches():
    safety = SafetyLayer(CFG)
    for t in (0.0, 0.01, 0.02, 0.3, 0.31, 0.9):  # 0.28 s late: logged only; 0.59 s: beyond the 0.5 s watchdog
        safety.setpoint(1.0, 0.0, t)
        sp = safety.update(frame(t, 1.0), t)
        assert sp.state.watchdog == (t == 0.9)
    assert sp.speed == 0.0
    assert safety.filter(DRIVE).drive_mode is DriveMode.BRAKE
    assert [(round(t, 2), c) for t, _, c in safety.log.entries] == [
        (0.3, "late tick: 0.280 s after the one before"),
        (0.9, "late tick: 0.590 s after the one before"),
        (0.9, "watchdog: no tick for 0.590 s (the host stalled), longer than the 0.500 s command watchdog"),
    ]
