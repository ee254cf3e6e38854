"""The real backend: the SPR's devices behind :class:`robot.hal.Robot`.

:class:`RealRobot` composes the drivers of ``robot/drivers`` — each on a byte stream it opens from the
port in :class:`RealConfig` (pyserial; ``tcp://host:port`` for Ethernet scanners) or is given already
open (tests, or a caller that owns the ports):

=========  ==========================================  =====================================
role       device                                       driver
=========  ==========================================  =====================================
vesc       VESC 6 drive controller (USB/UART)           :class:`~robot.drivers.vesc.VescDriver`
steering   Teensy + Roboclaw + absolute encoder         :class:`~robot.drivers.steering_mcu.SteeringMcuDriver`
lidar      horizontal 2D LiDAR, any SCIP 2.0 scanner    :class:`~robot.drivers.scip.ScipDriver`
           (Hokuyo UST-10LX over TCP, URG/UTM over USB)
lrf        vertical LRF, Hokuyo UTM-30LX (SCIP 2.0)     :class:`~robot.drivers.scip.ScipDriver`
gnss       NMEA 0183 receiver                           :class:`~robot.drivers.nmea.NmeaGnssDriver`
imu        IMU board, ``$PIMU`` lines                   :class:`~robot.drivers.nmea.SerialImuDriver`
cameras    OpenCV ``VideoCapture`` sources              :class:`~robot.drivers.camera.OpenCvCamera`
=========  ==========================================  =====================================

A device whose port is empty (and for which no stream is given) is absent: its field stays ``None``.

``read()`` polls every driver and returns what is new: the drive encoder from the VESC telemetry
(mechanical rpm = ERPM / pole pairs; position from the tachometer, ``tacho_per_erev`` steps per electrical
revolution, in ``drive.encoder_counts_per_rev`` counts per motor revolution), the steering angle from the
MCU's absolute encoder, scans, IMU, GNSS and the latest camera images (each camera is grabbed on its own
thread, so a blocking ``VideoCapture.read`` never stalls the control tick).

Faults: a silent device, corrupt frames (bad CRC/checksum), a VESC fault code or MCU fault flags appear
as one-line strings in ``SensorFrame.faults`` (and, when they start and end, in :attr:`RealRobot.faults`).
A silent or corrupt VESC or MCU delivers no encoder reading — as does an MCU reporting an ENCODER fault —
so the stack's :class:`robot.safety.SafetyLayer` brakes after its sensor timeout (latched). In addition
:meth:`RealRobot.send` brakes the drive itself while a device listed in ``RealConfig.interlock`` is
silent (by default the VESC and the MCU — also when they never answered, which the safety layer's
sensor watchdog, armed by a first reading, does not catch — and the LiDAR, whose silence would blind
the obstacle stop).

``send()`` maps :class:`ActuatorCommand` to the VESC (CURRENT → SET_CURRENT, DUTY → SET_DUTY, BRAKE →
SET_CURRENT_BRAKE, RPM → SET_RPM with mechanical rpm × pole pairs) and to the MCU (PWM + e-stop flag);
with ``estop`` the drive current is zero (the relays open in hardware) and the MCU latches its e-stop.
``clock()`` is ``time.monotonic``; ``sleep_until(t)`` waits.
"""

from __future__ import annotations

import math
import socket
import threading
import time
from collections.abc import Callable

from pydantic import Field

from robot.config import ConfigError, RobotConfig, Strict
from robot.drivers.camera import OpenCvCamera, open_capture
from robot.drivers.nmea import NmeaGnssDriver, SerialImuDriver
from robot.drivers.scip import ScanGeometry, ScipDriver
from robot.drivers.steering_mcu import McuFault, SteeringMcuDriver
from robot.drivers.vesc import FAULT_NAMES, Stream, VescDriver
from robot.hal import (
    ActuatorCommand,
    CameraImage,
    DriveEncoder,
    DriveMode,
    FaultLog,
    HardwareFault,
    LaserScan,
    SensorFrame,
    SteeringEncoder,
)

ROLES = ("vesc", "steering", "lidar", "lrf", "gnss", "imu")


# --------------------------------------------------------------------------------------------- config
class PortConfig(Strict):
    """A serial device: ``port`` (``/dev/ttyACM0``, ``tcp://host:port``; empty = not fitted), baud rate."""

    port: str = ""
    baud: int = Field(115200, ge=1200, le=12_000_000)


class VescPort(PortConfig):
    pole_pairs: int = Field(7, ge=1, le=64, description="motor pole pairs: ERPM / pole_pairs = rpm")
    tacho_per_erev: int = Field(6, ge=1, description="VESC tachometer steps per electrical revolution")
    keepalive: float = Field(0.1, gt=0.0, description="[s] re-send the set-point this often (< app timeout)")
    telemetry_rate_hz: float = Field(100.0, gt=0.0, le=1000.0, description="COMM_GET_VALUES per second")
    telemetry_timeout: float = Field(0.2, gt=0.0, description="[s] no telemetry -> silent")


class McuPort(PortConfig):
    zero_counts: int = Field(2048, ge=0, description="raw encoder counts at straight ahead (calibrated)")
    counts_sign: int = Field(1, description="+1 or -1: counts increase to the left (+1)")
    status_timeout: float = Field(0.1, gt=0.0, description="[s] no STATUS frame -> silent")


class ScipPort(PortConfig):
    """A SCIP 2.0 scanner; the step geometry defaults are the UTM-30LX's (UST-10LX: the same)."""

    steps_per_rev: int = Field(1440, ge=4)
    first_step: int = Field(0, ge=0)
    last_step: int = Field(1080, ge=1)
    front_step: int = Field(540, ge=0)
    range_min_mm: int = Field(100, ge=0)
    range_max_mm: int = Field(30000, gt=0)
    intensity: bool = Field(True, description="ME (ranges + intensity) instead of MD")
    scan_timeout: float = Field(0.2, gt=0.0, description="[s] no scan -> silent")

    def geometry(self) -> ScanGeometry:
        return ScanGeometry(
            self.steps_per_rev,
            self.first_step,
            self.last_step,
            self.front_step,
            self.range_min_mm,
            self.range_max_mm,
        )


class GnssPort(PortConfig):
    baud: int = Field(9600, ge=1200, le=12_000_000)
    uere_m: float = Field(2.5, gt=0.0, description="[m] 1σ = HDOP × uere_m")
    timeout: float = Field(2.0, gt=0.0, description="[s] no GGA -> silent")


class ImuPort(PortConfig):
    timeout: float = Field(0.1, gt=0.0, description="[s] no $PIMU line -> silent")


class CameraSource(Strict):
    """An OpenCV source for the robot config's camera ``name``: device index, file, or GStreamer string."""

    name: str
    source: str
    timeout: float = Field(0.5, gt=0.0, description="[s] no frame -> silent")


class RealConfig(Strict):
    vesc: VescPort = VescPort()
    steering: McuPort = McuPort()
    lidar: ScipPort = ScipPort()
    lrf: ScipPort = ScipPort()
    gnss: GnssPort = GnssPort()
    imu: ImuPort = ImuPort()
    cameras: tuple[CameraSource, ...] = ()
    interlock: tuple[str, ...] = Field(
        ("vesc", "steering", "lidar"), description="roles whose silence brakes the drive in send()"
    )
    max_current_a: float | None = Field(
        None, gt=0.0, description="[A] drive current clip; default drive.max_current_a"
    )


# --------------------------------------------------------------------------------------------- streams
class TcpStream:
    """A SCIP scanner on Ethernet (UST-10LX: ``tcp://192.168.0.10:10940``) as a non-blocking stream."""

    def __init__(self, host: str, port: int, timeout: float = 2.0) -> None:
        self.sock = socket.create_connection((host, port), timeout=timeout)
        self.sock.setblocking(False)

    def write(self, data: bytes) -> int:
        self.sock.sendall(data)
        return len(data)

    def read(self, size: int = 1) -> bytes:
        try:
            return self.sock.recv(size)
        except BlockingIOError:
            return b""

    def close(self) -> None:
        self.sock.close()


def open_stream(role: str, cfg: PortConfig) -> Stream:
    """Open ``cfg.port`` non-blocking; raise :class:`HardwareFault` naming the role and port."""
    try:
        if cfg.port.startswith("tcp://"):
            host, _, port = cfg.port[len("tcp://") :].rpartition(":")
            return TcpStream(host, int(port))
        import serial

        return serial.Serial(cfg.port, baudrate=cfg.baud, timeout=0, write_timeout=0.1)
    except (OSError, ValueError) as err:
        raise HardwareFault(f"{role}: cannot open {cfg.port} ({err})") from None


class _CameraThread:
    """Grabs frames continuously; :meth:`take` returns the newest one not yet taken."""

    def __init__(self, cam: OpenCvCamera, rate_hz: float) -> None:
        self.cam = cam
        self.period = 1.0 / rate_hz  # a file or a non-blocking source is paced at the camera's rate
        self._latest: CameraImage | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"camera-{cam.name}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            t0 = time.monotonic()
            img = self.cam.grab()
            if img is not None:
                with self._lock:
                    self._latest = img
            self._stop.wait(max(0.0, self.period - (time.monotonic() - t0)) if img is not None else 0.01)

    def take(self) -> CameraImage | None:
        with self._lock:
            img, self._latest = self._latest, None
        return img

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.cam.close()


# --------------------------------------------------------------------------------------------- robot
class RealRobot:
    """The SPR's hardware as a :class:`robot.hal.Robot` (see the module doc)."""

    def __init__(
        self,
        cfg: RealConfig = RealConfig(),
        robot_cfg: RobotConfig = RobotConfig(),
        streams: dict[str, Stream] | None = None,
        captures: dict[str, object] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        streams = dict(streams or {})
        unknown = sorted(set(streams) - set(ROLES))
        if unknown:
            raise ConfigError(f"real backend: unknown device roles {unknown} (known: {list(ROLES)})")
        bad = sorted(set(cfg.interlock) - set(ROLES) - {c.name for c in cfg.cameras})
        if bad:
            raise ConfigError(f"real.interlock: unknown roles {bad}")
        self.cfg, self.robot_cfg, self._clock = cfg, robot_cfg, clock
        self.faults = FaultLog()
        self._owned: list[object] = []  # streams this object opened (and closes)
        try:
            for role in ROLES:
                port_cfg = getattr(cfg, role)
                if role not in streams and port_cfg.port:
                    streams[role] = open_stream(role, port_cfg)
                    self._owned.append(streams[role])
        except HardwareFault:
            for st in self._owned:
                st.close()
            raise
        s = robot_cfg.sensors
        self.vesc = self.mcu = self.lidar = self.lrf = self.gnss = self.imu = None
        if "vesc" in streams:
            v = cfg.vesc
            self.vesc = VescDriver(
                streams["vesc"], clock, v.pole_pairs, v.keepalive, v.telemetry_rate_hz, v.telemetry_timeout
            )
            self.vesc.set_current(0.0)
        if "steering" in streams:
            m = cfg.steering
            self.mcu = SteeringMcuDriver(
                streams["steering"],
                clock,
                robot_cfg.steering.encoder_bits,
                m.zero_counts,
                m.counts_sign,
                m.status_timeout,
            )
            self.mcu.set_pwm(0.0)
        self._scan_mounts = {"lidar": s.lidar.mount.to_mount(), "lrf": s.lrf.mount.to_mount()}
        for role in ("lidar", "lrf"):
            if role in streams:
                p: ScipPort = getattr(cfg, role)
                drv = ScipDriver(streams[role], clock, p.geometry(), p.intensity, p.scan_timeout)
                drv.start()
                setattr(self, role, drv)
        if "gnss" in streams:
            self.gnss = NmeaGnssDriver(streams["gnss"], clock, cfg.gnss.uere_m, cfg.gnss.timeout)
        if "imu" in streams:
            self.imu = SerialImuDriver(streams["imu"], clock, s.imu.mount.to_mount(), cfg.imu.timeout)
        self.cameras: dict[str, _CameraThread] = {}
        by_name = {c.name: c for c in s.cameras if c.enabled}
        captures = dict(captures or {})
        for src in cfg.cameras:
            if src.name not in by_name:
                self.close()
                raise ConfigError(
                    f"real.cameras: {src.name!r} is not an enabled camera of the robot ({sorted(by_name)})"
                )
            if src.name not in captures:
                captures[src.name] = open_capture(src.source)
        timeouts = {c.name: c.timeout for c in cfg.cameras}
        for name, cap in captures.items():
            cc = by_name.get(name)
            if cc is None:
                self.close()
                raise ConfigError(f"real backend: capture {name!r} is not an enabled camera of the robot")
            cam = OpenCvCamera(
                cap, name, cc.intrinsics(), cc.mount.to_mount(), clock, timeouts.get(name, 0.5)
            )
            self.cameras[name] = _CameraThread(cam, cc.rate_hz)
        self._errors: dict[str, int] = {}
        self._active: set[str] = set()
        self._faulted: set[str] = set()
        self.last_sent: ActuatorCommand | None = None
        self._max_current = cfg.max_current_a or robot_cfg.drive.max_current_a
        self._brake_current = robot_cfg.control.brake_current(
            self._max_current
        )  # as hard as the speed loop may

    # ------------------------------------------------------------------------------------ HAL
    def clock(self) -> float:
        return self._clock()

    def sleep_until(self, t: float) -> None:
        delay = t - self._clock()
        if delay > 0:
            time.sleep(delay)

    def read(self) -> SensorFrame:
        now = self._clock()
        faults: list[str] = []
        drive = steering = lidar = lrf = imu = gnss = None
        if self.vesc is not None:
            new = self.vesc.poll()
            p = self.vesc.parser
            self._health("vesc", self.vesc.silent(), p.errors, p.last_error, faults)
            if new is not None:
                drive = self._drive_encoder(new)
                if new.fault_code:
                    faults.append(f"vesc: fault {FAULT_NAMES.get(new.fault_code, new.fault_code)}")
        if self.mcu is not None:
            new = self.mcu.poll()
            p = self.mcu.parser
            self._health("steering", self.mcu.silent(), p.errors, p.last_error, faults)
            if new is not None:
                flags = new.faults & ~McuFault.ESTOP  # ESTOP echoes our own command
                if flags:
                    faults.append(f"steering: MCU faults {flags!r}")
                if not new.faults & McuFault.ENCODER:  # a failed encoder read is no measurement
                    angle = self.mcu.counts_to_angle(new.raw_counts)
                    steering = SteeringEncoder(self.mcu.status_stamp, angle, new.raw_counts, int(new.faults))
        for role in ("lidar", "lrf"):
            drv: ScipDriver | None = getattr(self, role)
            if drv is None:
                continue
            scans = drv.poll()
            self._health(role, drv.silent(), drv.errors, drv.last_error, faults)
            if scans:
                scan = self._laser_scan(role, drv, scans[-1])
                lidar, lrf = (scan, lrf) if role == "lidar" else (lidar, scan)
        if self.imu is not None:
            got = self.imu.poll()
            h = self.imu.health
            self._health("imu", self.imu.silent(), h.errors, h.last_error, faults)
            imu = got[-1] if got else None
        if self.gnss is not None:
            got = self.gnss.poll()
            h = self.gnss.health
            self._health("gnss", self.gnss.silent(), h.errors, h.last_error, faults)
            gnss = got[-1] if got else None
        cams = []
        for name, th in self.cameras.items():
            img = th.take()
            self._health(name, th.cam.silent(), th.cam.failures, "no frame from the capture", faults)
            if img is not None:
                cams.append(img)
        return SensorFrame(
            stamp=now,
            cameras=tuple(cams),
            lidar=lidar,
            lrf=lrf,
            drive=drive,
            steering=steering,
            imu=imu,
            gnss=gnss,
            faults=tuple(faults),
        )

    def send(self, cmd: ActuatorCommand) -> None:
        tripped = any(r in self._faulted for r in self.cfg.interlock)
        if tripped and not cmd.estop and cmd.drive_mode != DriveMode.BRAKE:
            cmd = ActuatorCommand(cmd.stamp, DriveMode.BRAKE, self._brake_current, cmd.steering_pwm, False)
        self.last_sent = cmd
        if self.vesc is not None:
            v = float(cmd.drive_value) if math.isfinite(cmd.drive_value) else 0.0
            if cmd.estop:
                self.vesc.set_current(0.0)
            elif cmd.drive_mode == DriveMode.CURRENT:
                self.vesc.set_current(max(-self._max_current, min(self._max_current, v)))
            elif cmd.drive_mode == DriveMode.DUTY:
                self.vesc.set_duty(v)
            elif cmd.drive_mode == DriveMode.BRAKE:
                self.vesc.set_brake(min(abs(v), self._max_current))
            elif cmd.drive_mode == DriveMode.RPM:
                self.vesc.set_rpm(v)
        if self.mcu is not None:
            pwm = float(cmd.steering_pwm) if math.isfinite(cmd.steering_pwm) else 0.0
            self.mcu.set_pwm(0.0 if cmd.estop else pwm, estop=cmd.estop)

    def close(self) -> None:
        try:
            if getattr(self, "vesc", None) is not None:
                self.vesc.set_current(0.0)
            if getattr(self, "mcu", None) is not None:
                self.mcu.set_pwm(0.0)
            for role in ("lidar", "lrf"):
                if getattr(self, role, None) is not None:
                    getattr(self, role).stop()
        except OSError:
            pass
        for th in getattr(self, "cameras", {}).values():
            th.close()
        self.cameras = {}
        for s in self._owned:
            s.close()
        self._owned = []

    # ------------------------------------------------------------------------------------ helpers
    def _drive_encoder(self, v) -> DriveEncoder:
        d = self.robot_cfg.drive
        pp, steps = self.cfg.vesc.pole_pairs, self.cfg.vesc.tacho_per_erev
        counts = int(round(v.tachometer / (steps * pp) * d.encoder_counts_per_rev))
        return DriveEncoder(
            stamp=self.vesc.values_stamp,
            position_counts=counts,
            rpm=v.rpm / pp,
            counts_per_rev=d.encoder_counts_per_rev,
            gear_ratio=d.gear_ratio,
            current_a=v.avg_motor_current,
            voltage_v=v.v_in,
            fault=int(v.fault_code),
        )

    def _laser_scan(self, role: str, drv: ScipDriver, scan) -> LaserScan:
        g = drv.geometry
        return LaserScan(
            stamp=drv.last_scan_stamp,
            frame=role,
            angle_min=g.angle(scan.first_step),
            angle_increment=2.0 * math.pi / g.steps_per_rev,
            ranges=scan.ranges_m,
            range_min=g.range_min_mm / 1000.0,
            range_max=g.range_max_mm / 1000.0,
            mount=self._scan_mounts[role],
            intensities=scan.intensities,
        )

    def _health(self, role: str, silent: bool, errors: int, last_error: str, faults: list[str]) -> None:
        """Add this tick's fault strings for ``role`` and log when its faulted state starts or ends."""
        new_errors = errors - self._errors.get(role, 0)
        self._errors[role] = errors
        now = self._clock()
        msgs = []
        if silent:
            msgs.append(f"{role}: silent (no valid data)")
        if new_errors > 0:
            msgs.append(f"{role}: {new_errors} corrupt frame(s): {last_error}")
        faults.extend(msgs)
        if silent and role not in self._faulted:
            self._faulted.add(role)
            self.faults.add(now, role, msgs[0])
        elif not silent and role in self._faulted:
            self._faulted.discard(role)
            self.faults.add(now, role, "answering again")
        if new_errors > 0:
            self.faults.add(now, role, msgs[-1])

    @property
    def faulted(self) -> frozenset[str]:
        """Roles currently silent."""
        return frozenset(self._faulted)
