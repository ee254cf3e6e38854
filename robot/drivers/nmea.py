"""Line-based serial sensors: GNSS through NMEA 0183 (pynmea2) and the IMU's documented ASCII format.

GNSS: ``GGA`` sentences give the fix (lat, lon, altitude, quality, HDOP); every sentence's checksum is
checked (``pynmea2.parse(..., check=True)``) and a bad or unparsable one is counted, not raised.
The 1σ horizontal error is taken as ``HDOP × uere_m`` (user equivalent range error, config).

IMU: the SPR's IMU board streams one NMEA-style line per sample::

    $PIMU,<t_us>,<gx>,<gy>,<gz>,<ax>,<ay>,<az>*<XOR checksum, 2 hex digits>\r\n

gyro in rad/s, accel in m/s², both in the IMU frame; ``t_us`` the board's microsecond clock. The
checksum is the XOR of every byte between ``$`` and ``*``, as in NMEA 0183.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import pynmea2

from robot.drivers.vesc import Stream
from robot.hal import GnssFix, ImuReading, Mount


def nmea_checksum(body: str) -> str:
    c = 0
    for ch in body.encode("ascii"):
        c ^= ch
    return f"{c:02X}"


class LineReader:
    """Splits a byte stream into lines; keeps the partial tail."""

    def __init__(self, stream: Stream, max_line: int = 512) -> None:
        self.stream = stream
        self.max_line = max_line
        self._buf = bytearray()

    def lines(self) -> list[str]:
        self._buf.extend(self.stream.read(4096) or b"")
        out = []
        while True:
            i = self._buf.find(b"\n")
            if i < 0:
                if len(self._buf) > self.max_line:
                    self._buf.clear()
                return out
            raw = bytes(self._buf[:i]).strip()
            del self._buf[: i + 1]
            if raw:
                out.append(raw.decode("ascii", errors="replace"))


@dataclass
class _Health:
    errors: int = 0
    last_error: str = ""
    last_stamp: float = -1.0


class NmeaGnssDriver:
    """GNSS receiver on ``stream``: :meth:`poll` returns the new fixes as :class:`GnssFix`."""

    def __init__(self, stream: Stream, clock: Callable[[], float], uere_m: float = 2.5, timeout: float = 2.0):
        self.reader = LineReader(stream)
        self.clock = clock
        self.uere_m = uere_m
        self.timeout = timeout
        self.health = _Health()
        self._start = clock()

    def poll(self) -> list[GnssFix]:
        fixes = []
        for line in self.reader.lines():
            if not line.startswith("$"):
                continue
            try:
                msg = pynmea2.parse(line, check=True)
            except (pynmea2.ParseError, pynmea2.ChecksumError, ValueError) as err:
                self.health.errors += 1
                self.health.last_error = f"{type(err).__name__}: {line[:40]}"
                continue
            if isinstance(msg, pynmea2.types.talker.GGA):
                now = self.clock()
                self.health.last_stamp = now
                quality = int(msg.gps_qual or 0)
                if quality == 0 or msg.latitude in (None, "") or not msg.lat:
                    continue  # no fix: the receiver is alive but has nothing to say
                hdop = float(msg.horizontal_dil or 99.0)
                fixes.append(
                    GnssFix(
                        stamp=now,
                        lat=float(msg.latitude),
                        lon=float(msg.longitude),
                        alt=float(msg.altitude or 0.0),
                        std_m=hdop * self.uere_m,
                        quality=quality,
                    )
                )
        return fixes

    def silent(self) -> bool:
        ref = self.health.last_stamp if self.health.last_stamp >= 0 else self._start
        return self.clock() - ref > self.timeout


def format_imu_line(t_us: int, gyro, accel) -> bytes:
    (gx, gy, gz), (ax, ay, az) = gyro, accel
    body = f"PIMU,{int(t_us)},{gx:.6f},{gy:.6f},{gz:.6f},{ax:.5f},{ay:.5f},{az:.5f}"
    return f"${body}*{nmea_checksum(body)}\r\n".encode("ascii")


class SerialImuDriver:
    """The IMU board on ``stream`` in the ``$PIMU`` format above."""

    def __init__(
        self, stream: Stream, clock: Callable[[], float], mount: Mount = Mount(), timeout: float = 0.1
    ):
        self.reader = LineReader(stream)
        self.clock = clock
        self.mount = mount
        self.timeout = timeout
        self.health = _Health()
        self._start = clock()

    def parse(self, line: str) -> ImuReading:
        if not line.startswith("$PIMU,") or "*" not in line:
            raise ValueError(f"not a $PIMU line: {line[:30]!r}")
        body, cs = line[1:].rsplit("*", 1)
        if nmea_checksum(body) != cs.strip().upper():
            raise ValueError(f"IMU checksum mismatch in {line[:30]!r}")
        f = body.split(",")
        if len(f) != 8:
            raise ValueError(f"IMU line has {len(f) - 1} fields, expected 7")
        g = tuple(float(x) for x in f[2:5])
        a = tuple(float(x) for x in f[5:8])
        return ImuReading(stamp=self.clock(), gyro=g, accel=a, mount=self.mount)

    def poll(self) -> list[ImuReading]:
        out = []
        for line in self.reader.lines():
            try:
                out.append(self.parse(line))
                self.health.last_stamp = out[-1].stamp
            except ValueError as err:
                self.health.errors += 1
                self.health.last_error = str(err)
        return out

    def silent(self) -> bool:
        ref = self.health.last_stamp if self.health.last_stamp >= 0 else self._start
        return self.clock() - ref > self.timeout
