import math

import numpy as np
import pytest

from perception.geometry import Mount
from robot.config import RobotConfig
from robot.hal import ActuatorCommand, DriveEncoder, DriveMode, LaserScan, SensorFrame, SteeringEncoder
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
