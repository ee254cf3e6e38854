"""RealRobot against emulated devices on pseudo-terminals (the emulators of the driver tests)."""

import contextlib
import math
import struct
import time
from pathlib import Path

import numpy as np
import pytest

from perception.geometry import Pose2
from robot.config import ConfigError, RobotConfig, SensorsConfig
from robot.drivers import steering_mcu as mcu
from robot.drivers import vesc
from robot.drivers.nmea import format_imu_line, nmea_checksum
from robot.hal import ActuatorCommand, DriveMode, HardwareFault
from robot.lowlevel import LowLevelController
from robot.real import RealConfig, RealRobot, ScipPort, open_stream
from robot.runner import RobotRunConfig, load_route, load_run_config
from robot.safety import SafetyLayer
from tests.robot.emulators import WAIT_S, PtyDevice
from tests.robot.test_scip import UtmEmulator
from tests.robot.test_steering_mcu import McuEmulator
from tests.robot.test_vesc import VescEmulator

EXAMPLE = Path(__file__).resolve().parents[2] / "robot" / "examples" / "robot.toml"
GGA = "GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"


class LineEmitter(PtyDevice):
    """Sends a fixed line every ``period`` of its time (an IMU board or a GNSS receiver); live."""

    def __init__(self, line: bytes, period: float):
        super().__init__()
        self.line, self.period, self.t, self._due = line, period, 0.0, 0.0
        self.live(period)

    def advance(self, dt):
        self.t += dt
        while self._due <= self.t + 1e-9:
            if self.answering:
                self.write(self.line)
            self._due += self.period


def _mcu(**kw) -> McuEmulator:
    """The steering MCU, streaming STATUS at its rate in real time (the robot reads live devices)."""
    return McuEmulator(**kw).live(McuEmulator.PERIOD)


def _utm(**kw) -> UtmEmulator:
    """A scanner, streaming at 40 Hz in real time."""
    return UtmEmulator(**kw).live(UtmEmulator.PERIOD)


class FakeCapture:
    def __init__(self, w=64, h=48):
        self.frame = np.zeros((h, w, 3), np.uint8)
        self.frame[..., 0] = 200  # blue in BGR
        self.released = False

    def read(self):
        return True, self.frame.copy()

    def release(self):
        self.released = True


def _robot_cfg():
    from robot.config import PATROL_CAMERAS

    return RobotConfig(sensors=SensorsConfig(cameras=PATROL_CAMERAS))


def _until(robot, pred, timeout=WAIT_S):
    """Read frames until ``pred(frame)``; returns the frames read."""
    frames = []
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        frames.append(robot.read())
        if pred(frames[-1]):
            return frames
        time.sleep(0.004)
    raise AssertionError(f"condition not met; last faults: {frames[-1].faults if frames else None}")


@contextlib.contextmanager
def _devices(**kw):
    with contextlib.ExitStack() as st:
        devs = {k: st.enter_context(v) for k, v in kw.items()}
        ports = {k: d.open_client() for k, d in devs.items()}
        try:
            yield devs, ports
        finally:
            for p in ports.values():
                p.close()


def test_commands_arrive_byte_correct():
    with _devices(vesc=VescEmulator(), steering=_mcu()) as (dev, ports):
        robot = RealRobot(RealConfig(), _robot_cfg(), streams=ports)
        assert dev["vesc"].wait_for(lambda: dev["vesc"].commands[:1] == [vesc.cmd_set_current(0.0)])

        def first_pwm():
            return [f[2] for f in dev["steering"].frames[:1]]

        assert dev["steering"].wait_for(lambda: first_pwm() == [struct.pack(">hB", 0, 0)])
        n0, m0 = len(dev["vesc"].commands), len(dev["steering"].frames)
        robot.send(ActuatorCommand(1.0, DriveMode.CURRENT, 5.0, 0.3))
        robot.send(ActuatorCommand(1.0, DriveMode.CURRENT, 99.0, -1.5))  # clipped to 40 A and PWM -1
        robot.send(ActuatorCommand(1.0, DriveMode.DUTY, 0.2, 0.0))
        robot.send(ActuatorCommand(1.0, DriveMode.BRAKE, 12.0, 0.0))
        robot.send(ActuatorCommand(1.0, DriveMode.RPM, 1000.0, 0.0))  # mechanical rpm -> ERPM (7 pole pairs)
        robot.send(ActuatorCommand(1.0, DriveMode.CURRENT, 8.0, 0.5, estop=True))

        def sets():
            return [c for c in dev["vesc"].commands[n0:] if c[0] != vesc.CommPacketId.COMM_GET_VALUES]

        assert dev["vesc"].wait_for(lambda: len(sets()) >= 6)
        assert sets()[:6] == [
            bytes([6]) + struct.pack(">i", 5000),
            bytes([6]) + struct.pack(">i", 40000),
            bytes([5]) + struct.pack(">i", 20000),
            bytes([7]) + struct.pack(">i", 12000),
            bytes([8]) + struct.pack(">i", 7000),
            bytes([6]) + struct.pack(">i", 0),
        ]

        def pwm():
            return [f[2] for f in dev["steering"].frames[m0:] if f[0] == mcu.MsgType.SET_PWM]

        assert dev["steering"].wait_for(lambda: len(pwm()) >= 6)
        assert pwm()[:6] == [struct.pack(">hB", 9830, 0), struct.pack(">hB", -32767, 0)] + [
            struct.pack(">hB", 0, 0)
        ] * 3 + [struct.pack(">hB", 0, 1)]  # e-stop: zero PWM, flag set
        robot.close()


def test_telemetry_becomes_sensor_frames():
    cfg = _robot_cfg()
    imu_line = format_imu_line(123, (0.01, -0.02, 0.3), (0.1, 0.2, 9.81))
    gga = f"${GGA}*{nmea_checksum(GGA)}\r\n".encode()
    emulators = dict(
        vesc=VescEmulator(),
        steering=_mcu(raw_counts=2048 + 100),
        lidar=_utm(),
        lrf=_utm(),
        imu=LineEmitter(imu_line, 0.01),
        gnss=LineEmitter(gga, 0.1),
    )
    with _devices(**emulators) as (dev, ports):
        cap = FakeCapture()
        robot = RealRobot(RealConfig(), cfg, streams=ports, captures={"left": cap})
        seen = {}

        def collect(f):
            for k in ("drive", "steering", "lidar", "lrf", "imu", "gnss"):
                if getattr(f, k) is not None:
                    seen[k] = getattr(f, k)
            if f.cameras:
                seen["camera"] = f.cameras[0]
            return len(seen) == 7

        _until(robot, collect)
        d = seen["drive"]
        assert d.rpm == pytest.approx(1000.0) and d.gear_ratio == 22.0 and d.voltage_v == pytest.approx(46.8)
        assert d.position_counts == round(1234 / (6 * 7) * 16384) and d.current_a == pytest.approx(3.25)
        assert seen["steering"].angle == pytest.approx(100 * 2 * math.pi / 4096)
        assert seen["steering"].raw_counts == 2148
        for role in ("lidar", "lrf"):
            s = seen[role]
            assert s.frame == role and len(s.ranges) == 1081 and np.isnan(s.ranges[5])
            assert s.angle_min == pytest.approx(-3 * math.pi / 4)
            assert s.angle_increment == pytest.approx(math.radians(0.25))
            assert s.intensities is not None and s.range_max == pytest.approx(30.0)
        assert seen["lrf"].mount == cfg.sensors.lrf.mount.to_mount()  # the vertical LRF's mount, from config
        assert seen["lidar"].mount == cfg.sensors.lidar.mount.to_mount()
        assert seen["imu"].gyro == pytest.approx((0.01, -0.02, 0.3))
        assert seen["imu"].mount == cfg.sensors.imu.mount.to_mount()
        assert seen["gnss"].lat == pytest.approx(48.1173)
        cam = seen["camera"]
        assert cam.name == "left" and cam.image.shape == (48, 64, 3) and cam.image[0, 0, 2] == 200  # RGB
        assert cam.intrinsics.width == 64 and cam.intrinsics.fx == pytest.approx(640 / 2 * 64 / 640)
        assert cam.extrinsics.yaw == pytest.approx(math.pi / 2)
        robot.close()
        assert cap.released and dev["lidar"].wait_for(lambda: b"QT" in dev["lidar"].lines)


def _safety_loop(robot, loops, until, speed=1.0, timeout=WAIT_S):
    """The stack's control tail: set-point → safety → low-level loops → safety filter → send."""
    safety, low = loops
    end = time.monotonic() + timeout
    frames, cmds = [], []
    while time.monotonic() < end:
        now = robot.clock()
        f = robot.read()
        safety.setpoint(speed, 0.1, now)
        sp = safety.update(f, now)
        cmd = safety.filter(low.update(f, sp.speed, sp.steer, now))
        robot.send(cmd)
        frames.append(f)
        cmds.append(cmd)
        if until(safety, f, cmd):
            return safety, frames, cmds
        time.sleep(0.004)
    raise AssertionError(f"safety never stopped the robot: {safety.state.summary()}")


def test_a_silent_vesc_is_reported_and_the_safety_layer_brakes():
    cfg = _robot_cfg()
    with _devices(vesc=VescEmulator(), steering=_mcu()) as (dev, ports):
        robot = RealRobot(RealConfig(interlock=()), cfg, streams=ports)  # safety layer alone
        loops = SafetyLayer(cfg), LowLevelController(cfg)
        _safety_loop(robot, loops, lambda s, f, c: f.drive is not None and c.drive_mode == DriveMode.CURRENT)
        dev["vesc"].answering = False
        _safety, frames, cmds = _safety_loop(robot, loops, lambda s, f, c: s.state.sensor_timeout)
        assert any("vesc: silent" in x for f in frames for x in f.faults)
        assert cmds[-1].drive_mode == DriveMode.BRAKE and cmds[-1].drive_value > 0
        n = len(dev["vesc"].commands)
        robot.send(cmds[-1])
        brake = vesc.CommPacketId.COMM_SET_CURRENT_BRAKE
        assert dev["vesc"].wait_for(lambda: brake in [c[0] for c in dev["vesc"].commands[n:]])
        assert any(src == "vesc" and "silent" in why for _, src, why in robot.faults.entries)
        robot.close()


def test_corrupt_mcu_frames_are_reported_and_the_safety_layer_brakes():
    cfg = _robot_cfg()
    with _devices(vesc=VescEmulator(), steering=_mcu()) as (dev, ports):
        robot = RealRobot(RealConfig(interlock=()), cfg, streams=ports)
        loops = SafetyLayer(cfg), LowLevelController(cfg)
        _safety_loop(robot, loops, lambda s, f, c: f.steering is not None)
        dev["steering"].corrupt = True
        _safety, frames, cmds = _safety_loop(robot, loops, lambda s, f, c: s.state.sensor_timeout)
        assert any("steering:" in x and "corrupt" in x and "CRC" in x for f in frames for x in f.faults)
        assert all(f.steering is None for f in frames[-5:])
        assert cmds[-1].drive_mode == DriveMode.BRAKE and cmds[-1].steering_pwm == 0.0
        robot.close()


def test_mcu_encoder_fault_withholds_the_angle_and_estop_reaches_both_devices():
    cfg = _robot_cfg()
    with _devices(vesc=VescEmulator(), steering=_mcu()) as (dev, ports):
        robot = RealRobot(RealConfig(), cfg, streams=ports)
        _until(robot, lambda f: f.steering is not None)
        dev["steering"].faults |= mcu.McuFault.ENCODER
        frames = _until(robot, lambda f: any("ENCODER" in x for x in f.faults))
        assert frames[-1].steering is None
        safety = SafetyLayer(cfg)
        safety.estop(robot.clock(), "test")
        cmd = safety.filter(ActuatorCommand(robot.clock(), DriveMode.CURRENT, 10.0, 0.4))
        assert cmd.estop
        m0, n0 = len(dev["steering"].frames), len(dev["vesc"].commands)
        robot.send(cmd)
        estop_frame = struct.pack(">hB", 0, 1)
        assert dev["steering"].wait_for(lambda: any(f[2] == estop_frame for f in dev["steering"].frames[m0:]))
        assert dev["vesc"].wait_for(lambda: vesc.cmd_set_current(0.0) in dev["vesc"].commands[n0:])
        assert vesc.cmd_set_current(10.0) not in dev["vesc"].commands[n0:]
        robot.close()


def test_lidar_silence_trips_the_interlock():
    cfg = _robot_cfg()
    with _devices(vesc=VescEmulator(), lidar=_utm()) as (dev, ports):
        # the LiDAR's timeout is what trips; the VESC's is long, so that only the LiDAR can
        patient_vesc = RealConfig().vesc.model_copy(update={"telemetry_timeout": 5.0})
        robot = RealRobot(RealConfig(lidar=ScipPort(scan_timeout=0.5), vesc=patient_vesc), cfg, streams=ports)
        _until(robot, lambda f: f.lidar is not None)
        n = len(dev["vesc"].commands)
        robot.send(ActuatorCommand(robot.clock(), DriveMode.CURRENT, 10.0, 0.0))
        assert dev["vesc"].wait_for(lambda: vesc.cmd_set_current(10.0) in dev["vesc"].commands[n:])
        dev["lidar"].answering = False
        _until(robot, lambda f: "lidar" in robot.faulted and any("lidar: silent" in x for x in f.faults))
        n = len(dev["vesc"].commands)
        robot.send(ActuatorCommand(robot.clock(), DriveMode.CURRENT, 10.0, 0.0))
        assert robot.last_sent.drive_mode == DriveMode.BRAKE
        brake = vesc.cmd_set_brake(-cfg.control.speed.out_min)  # the speed loop's braking limit, 27 A
        assert dev["vesc"].wait_for(lambda: brake in dev["vesc"].commands[n:])
        robot.close()


def test_configuration_errors_are_one_line_and_name_the_thing():
    with pytest.raises(ConfigError, match="unknown device roles"):
        RealRobot(RealConfig(), _robot_cfg(), streams={"wheel": None})
    with pytest.raises(ConfigError, match=r"real\.interlock"):
        RealRobot(RealConfig(interlock=("radar",)), _robot_cfg(), streams={})
    with pytest.raises(ConfigError, match="'front'"):
        RealRobot(RealConfig(), _robot_cfg(), captures={"front": FakeCapture()})
    with pytest.raises(HardwareFault, match="/dev/does-not-exist"):
        open_stream("vesc", RealConfig().vesc.model_copy(update={"port": "/dev/does-not-exist"}))


def test_example_config_validates_and_builds_the_stack():
    from robot.stack import Stack

    cfg = load_run_config(EXAMPLE)
    route = load_route(cfg, EXAMPLE.parent)
    assert route.shape[1] == 2 and len(route) >= 2
    assert cfg.real.vesc.port and cfg.real.steering.port and cfg.real.lrf.port and cfg.real.lidar.port
    assert {c.name for c in cfg.real.cameras} <= {c.name for c in cfg.robot.sensors.cameras}
    stack = Stack(cfg.robot, cfg.stack, route, (cfg.origin.lat, cfg.origin.lon), cfg.start.pose())
    assert set(stack.pipelines) == set(cfg.stack.perception.cameras)


def test_run_config_errors_name_file_and_field(tmp_path):
    p = tmp_path / "robot.toml"
    p.write_text('[real.vesc]\nport = "/dev/ttyACM0"\npole_pair = 7\n')
    with pytest.raises(ConfigError, match=r"robot.toml: real.vesc.pole_pair: unknown key"):
        load_run_config(p)
    p.write_text('[route]\nfile = "route.csv"\n')
    with pytest.raises(ConfigError, match=r"route\.csv: no such file"):
        load_run_config(p)
    (tmp_path / "route.csv").write_text("x,y\n0,0\n5,0\n5,abc\n")
    with pytest.raises(ConfigError, match=r"route\.csv: not a route"):
        load_run_config(p)
    (tmp_path / "route.csv").write_text("x,y\n0,0\n5,0\n5,5\n")
    cfg = load_run_config(p)
    np.testing.assert_allclose(load_route(cfg, tmp_path), [[0, 0], [5, 0], [5, 5]])
    p.write_text("[route]\nwaypoints = [[0, 0]]\n")
    with pytest.raises(ConfigError, match="route"):
        load_run_config(p)
    assert RobotRunConfig().start.pose() == Pose2(0.0, 0.0, 0.0)


def test_checkerboard_calibration_recovers_the_camera_mount():
    """docs/deployment.md: a board on the ground, rendered through a known mount, gives that mount back."""
    import cv2

    from perception.camera import pixel_to_ground
    from robot.examples.calibrate_camera import board_points_base, find_corners, solve_board

    cam = _robot_cfg().sensors.cameras[0]  # "left": looks sideways, pitched 28 deg down
    truth = cam.mount.to_mount()
    intr, ss = cam.intrinsics(), 3
    cols, rows, sq, origin, yaw = 9, 6, 0.1, (0.15, 1.7), math.radians(5.0)
    hi = intr.scaled(intr.width * ss, intr.height * ss)
    v, u = np.mgrid[0 : hi.height, 0 : hi.width]
    g = pixel_to_ground(np.column_stack((u.ravel(), v.ravel())).astype(float), hi, truth)
    c, s = math.cos(yaw), math.sin(yaw)
    rel = (g - np.asarray(origin)) @ np.array([[c, -s], [s, c]])  # ground -> board axes: R(yaw).T per point
    i, j = np.floor(rel[:, 0] / sq) + 1, np.floor(rel[:, 1] / sq) + 1  # square indices, outer square = 0
    inside = (i >= 0) & (i <= cols) & (j >= 0) & (j <= rows)
    img = np.where(inside & ((i + j) % 2 == 0), 0, 255).astype(np.float32).reshape(hi.height, hi.width)
    img = cv2.resize(img, (intr.width, intr.height), interpolation=cv2.INTER_AREA).astype(np.uint8)
    corners = find_corners(img, cols, rows)
    obj = board_points_base(cols, rows, sq, origin, yaw)
    rough = type(truth)(truth.x + 0.3, truth.y - 0.2, truth.z + 0.2)  # a tape measure's worth
    mount, err = solve_board(corners, cols, rows, obj, intr, nominal=rough)
    assert err < 0.5
    assert np.allclose([mount.x, mount.y, mount.z], [truth.x, truth.y, truth.z], atol=0.02)
    assert np.allclose(
        [mount.roll, mount.pitch, mount.yaw], [truth.roll, truth.pitch, truth.yaw], atol=math.radians(0.5)
    )


def test_a_device_that_never_answers_trips_the_interlock():
    """The safety layer's encoder watchdog arms on a first reading; a never-answering MCU is caught here."""
    cfg = _robot_cfg()
    mcu_dev = _mcu()
    mcu_dev.answering = False
    with _devices(vesc=VescEmulator(), steering=mcu_dev) as (dev, ports):
        real = RealConfig(steering=RealConfig().steering.model_copy(update={"status_timeout": 0.1}))
        robot = RealRobot(real, cfg, streams=ports)
        frames = _until(robot, lambda f: "steering" in robot.faulted)
        assert any("steering: silent" in x for x in frames[-1].faults) and frames[-1].steering is None
        n = len(dev["vesc"].commands)
        robot.send(ActuatorCommand(robot.clock(), DriveMode.CURRENT, 10.0, 0.2))
        assert robot.last_sent.drive_mode == DriveMode.BRAKE and robot.last_sent.steering_pwm == 0.2
        brake = vesc.cmd_set_brake(-cfg.control.speed.out_min)  # the speed loop's braking limit, 27 A
        assert dev["vesc"].wait_for(lambda: brake in dev["vesc"].commands[n:])
        robot.close()


def test_corrupt_scans_and_bad_imu_checksums_are_reported():
    cfg = _robot_cfg()
    bad_imu = bytearray(format_imu_line(1, (0.0, 0.0, 0.1), (0.0, 0.0, 9.8)))
    bad_imu[-4:-2] = b"00" if bad_imu[-4:-2] != b"00" else b"11"  # wrong XOR checksum
    with _devices(vesc=VescEmulator(), lidar=_utm(corrupt=True), imu=LineEmitter(bytes(bad_imu), 0.01)) as (
        _dev,
        ports,
    ):
        robot = RealRobot(RealConfig(lidar=ScipPort(scan_timeout=0.15)), cfg, streams=ports)
        frames = _until(robot, lambda f: "lidar" in robot.faulted and "imu" in robot.faulted)
        faults = [x for f in frames for x in f.faults]
        assert any(x.startswith("lidar:") and "corrupt" in x and "checksum" in x for x in faults)
        assert any(x.startswith("imu:") and "corrupt" in x and "checksum" in x for x in faults)
        assert all(f.lidar is None and f.imu is None for f in frames)
        robot.send(ActuatorCommand(robot.clock(), DriveMode.CURRENT, 10.0, 0.0))
        assert robot.last_sent.drive_mode == DriveMode.BRAKE  # the LiDAR is in the interlock
        robot.close()
