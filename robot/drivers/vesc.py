"""VESC 6 drive controller over UART/USB: the real packet protocol (bldc firmware ``comm/packet.c``,
``comm/commands.c``), on an already-open byte stream so that it can be tested against an emulator.

Framing (firmware ``packet.c``)::

    short: 0x02 | len (1 byte)  | payload | CRC16 (big-endian) | 0x03      (len <= 255)
    long:  0x03 | len (2 bytes) | payload | CRC16 (big-endian) | 0x03

CRC16 is CRC-16/XMODEM (poly 0x1021, init 0, no reflection) over the payload, computed with
crcmod (``crcmod-plus``). The payload's first byte is the command id (``COMM_PACKET_ID``).
Scaling of the set-points and of ``COMM_GET_VALUES`` follows ``commands.c`` (firmware 5.x/6.x):
current in mA, duty × 100000, ERPM as integers; the telemetry fields as listed in :data:`VALUES_LAYOUT`.

The VESC stops the motor when it receives no command for its *app timeout* (``app_conf.timeout_msec``,
1000 ms by default). :class:`VescDriver` keeps the motor alive by re-sending the last set-point (or
``COMM_ALIVE``) at least every ``keepalive`` seconds, and reports the device as silent when no
telemetry came back within ``telemetry_timeout``.

pyvesc (PyPI, 2017) was not used: it depends on the unmaintained PyCRC and its GET_VALUES layout
predates firmware 3.x; this module is the small codec instead, on the maintained crcmod-plus.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum
from typing import Protocol

import crcmod.predefined

_crc16 = crcmod.predefined.mkCrcFun("xmodem")


class Stream(Protocol):
    """What the drivers need of a serial port (``serial.Serial`` satisfies it): non-blocking reads."""

    def write(self, data: bytes) -> int | None: ...

    def read(self, size: int = 1) -> bytes: ...


class CommPacketId(IntEnum):
    COMM_FW_VERSION = 0
    COMM_GET_VALUES = 4
    COMM_SET_DUTY = 5
    COMM_SET_CURRENT = 6
    COMM_SET_CURRENT_BRAKE = 7
    COMM_SET_RPM = 8
    COMM_SET_POS = 9
    COMM_SET_HANDBRAKE = 10
    COMM_ALIVE = 30


MAX_PAYLOAD = 512  # PACKET_MAX_PL_LEN in the firmware's packet.h


class PacketError(ValueError):
    """A frame with a bad CRC, length or terminator."""


def crc16(payload: bytes) -> int:
    return _crc16(payload)


def encode_packet(payload: bytes) -> bytes:
    """Frame ``payload`` as the firmware expects."""
    n = len(payload)
    if n == 0:
        raise ValueError("empty VESC payload")
    if n <= 255:
        head = bytes((0x02, n))
    elif n <= MAX_PAYLOAD:
        head = bytes((0x03,)) + struct.pack(">H", n)
    else:
        raise ValueError(f"VESC payload of {n} bytes is too long")
    return head + payload + struct.pack(">H", crc16(payload)) + b"\x03"


class PacketParser:
    """Incremental decoder: feed bytes as they arrive, get complete payloads out.

    Garbage before a start byte is skipped; a frame with a wrong CRC or terminator is counted in
    ``errors`` (and the parser resynchronises on the next start byte).
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.errors = 0
        self.last_error = ""

    def feed(self, data: bytes) -> list[bytes]:
        self._buf.extend(data)
        out: list[bytes] = []
        while True:
            # Resynchronise on a start byte.
            while self._buf and self._buf[0] not in (0x02, 0x03):
                del self._buf[0]
            if len(self._buf) < 2:
                return out
            if self._buf[0] == 0x02:
                n, hdr = self._buf[1], 2
            else:
                if len(self._buf) < 3:
                    return out
                n, hdr = struct.unpack(">H", self._buf[1:3])[0], 3
            total = hdr + n + 3
            if n == 0 or n > MAX_PAYLOAD:
                self._reject(f"impossible length {n}")
                continue
            if len(self._buf) < total:
                return out
            payload = bytes(self._buf[hdr : hdr + n])
            crc = struct.unpack(">H", self._buf[hdr + n : hdr + n + 2])[0]
            if self._buf[total - 1] != 0x03:
                self._reject("bad terminator")
                continue
            if crc != crc16(payload):
                self._reject(f"CRC mismatch (got 0x{crc:04x}, computed 0x{crc16(payload):04x})")
                continue
            del self._buf[:total]
            out.append(payload)

    def _reject(self, why: str) -> None:
        self.errors += 1
        self.last_error = why
        del self._buf[0]  # drop the false start byte and look for the next frame


# --------------------------------------------------------------------------------------- commands
def cmd_set_current(amps: float) -> bytes:
    return struct.pack(">Bi", CommPacketId.COMM_SET_CURRENT, int(round(amps * 1000.0)))


def cmd_set_brake(amps: float) -> bytes:
    return struct.pack(">Bi", CommPacketId.COMM_SET_CURRENT_BRAKE, int(round(abs(amps) * 1000.0)))


def cmd_set_duty(duty: float) -> bytes:
    return struct.pack(">Bi", CommPacketId.COMM_SET_DUTY, int(round(max(-1.0, min(1.0, duty)) * 100000.0)))


def cmd_set_rpm(erpm: float) -> bytes:
    return struct.pack(">Bi", CommPacketId.COMM_SET_RPM, int(round(erpm)))


def cmd_get_values() -> bytes:
    return bytes((CommPacketId.COMM_GET_VALUES,))


def cmd_alive() -> bytes:
    return bytes((CommPacketId.COMM_ALIVE,))


# (name, struct code, divisor) in COMM_GET_VALUES order (bldc commands.c, firmware 5.x/6.x).
VALUES_LAYOUT: tuple[tuple[str, str, float], ...] = (
    ("temp_fet", "h", 10.0),
    ("temp_motor", "h", 10.0),
    ("avg_motor_current", "i", 100.0),
    ("avg_input_current", "i", 100.0),
    ("avg_id", "i", 100.0),
    ("avg_iq", "i", 100.0),
    ("duty_now", "h", 1000.0),
    ("rpm", "i", 1.0),
    ("v_in", "h", 10.0),
    ("amp_hours", "i", 10000.0),
    ("amp_hours_charged", "i", 10000.0),
    ("watt_hours", "i", 10000.0),
    ("watt_hours_charged", "i", 10000.0),
    ("tachometer", "i", 1.0),
    ("tachometer_abs", "i", 1.0),
    ("fault_code", "B", 1.0),
)
_VALUES_FMT = ">" + "".join(code for _, code, _ in VALUES_LAYOUT)
_VALUES_SIZE = struct.calcsize(_VALUES_FMT)
_INT_FIELDS = {"tachometer", "tachometer_abs", "fault_code"}

FAULT_NAMES = {
    0: "NONE",
    1: "OVER_VOLTAGE",
    2: "UNDER_VOLTAGE",
    3: "DRV",
    4: "ABS_OVER_CURRENT",
    5: "OVER_TEMP_FET",
    6: "OVER_TEMP_MOTOR",
}


@dataclass(frozen=True)
class VescValues:
    """Telemetry of ``COMM_GET_VALUES`` in SI units; rpm is electrical RPM (ERPM)."""

    temp_fet: float
    temp_motor: float
    avg_motor_current: float
    avg_input_current: float
    avg_id: float
    avg_iq: float
    duty_now: float
    rpm: float
    v_in: float
    amp_hours: float
    amp_hours_charged: float
    watt_hours: float
    watt_hours_charged: float
    tachometer: int
    tachometer_abs: int
    fault_code: int

    @property
    def fault(self) -> str:
        return FAULT_NAMES.get(self.fault_code, f"FAULT_{self.fault_code}")


def decode_values(payload: bytes) -> VescValues:
    """Parse a ``COMM_GET_VALUES`` reply (newer firmware appends fields; they are ignored)."""
    if not payload or payload[0] != CommPacketId.COMM_GET_VALUES:
        raise PacketError("not a COMM_GET_VALUES reply")
    body = payload[1:]
    if len(body) < _VALUES_SIZE:
        raise PacketError(f"COMM_GET_VALUES reply too short: {len(body)} < {_VALUES_SIZE} bytes")
    raw = struct.unpack(_VALUES_FMT, body[:_VALUES_SIZE])
    vals = {
        name: (int(r) if name in _INT_FIELDS else r / div) for (name, _, div), r in zip(VALUES_LAYOUT, raw)
    }
    return VescValues(**vals)


def encode_values(v: VescValues) -> bytes:
    """The inverse of :func:`decode_values` (used by the emulator and tests)."""
    raw = [int(round(getattr(v, name) * div)) for name, _, div in VALUES_LAYOUT]
    return bytes((CommPacketId.COMM_GET_VALUES,)) + struct.pack(_VALUES_FMT, *raw)


# --------------------------------------------------------------------------------------- driver
class VescDriver:
    """Talks to one VESC over ``stream``.

    pole_pairs converts ERPM to mechanical motor RPM. ``clock`` returns seconds (monotonic).
    Call :meth:`poll` often (every control tick): it sends keep-alives, requests telemetry at
    ``telemetry_rate_hz`` and parses what arrived.
    """

    def __init__(
        self,
        stream: Stream,
        clock: Callable[[], float],
        pole_pairs: int = 7,
        keepalive: float = 0.1,
        telemetry_rate_hz: float = 50.0,
        telemetry_timeout: float = 0.5,
    ) -> None:
        self.stream = stream
        self.clock = clock
        self.pole_pairs = pole_pairs
        self.keepalive = keepalive
        self.telemetry_period = 1.0 / telemetry_rate_hz
        self.telemetry_timeout = telemetry_timeout
        self.parser = PacketParser()
        self.values: VescValues | None = None
        self.values_stamp = -1.0
        self._last_cmd: bytes = cmd_set_current(0.0)
        self._last_sent = -1e9
        self._last_request = -1e9
        self._start = clock()

    # set-points
    def set_current(self, amps: float) -> None:
        self._send(cmd_set_current(amps))

    def set_brake(self, amps: float) -> None:
        self._send(cmd_set_brake(amps))

    def set_duty(self, duty: float) -> None:
        self._send(cmd_set_duty(duty))

    def set_rpm(self, motor_rpm: float) -> None:
        """The VESC's own speed loop; ``motor_rpm`` is mechanical, sent as ERPM."""
        self._send(cmd_set_rpm(motor_rpm * self.pole_pairs))

    def _send(self, payload: bytes) -> None:
        self._last_cmd = payload
        self.stream.write(encode_packet(payload))
        self._last_sent = self.clock()

    def poll(self) -> VescValues | None:
        """Keep-alive, telemetry request, and parse replies; returns new telemetry or None."""
        now = self.clock()
        if now - self._last_sent >= self.keepalive:
            self._send(self._last_cmd)
        if now - self._last_request >= self.telemetry_period:
            self.stream.write(encode_packet(cmd_get_values()))
            self._last_request = now
        new = None
        data = self.stream.read(4096)
        for payload in self.parser.feed(data or b""):
            if payload[0] == CommPacketId.COMM_GET_VALUES:
                try:
                    self.values = new = decode_values(payload)
                    self.values_stamp = now
                except PacketError as err:
                    self.parser.errors += 1
                    self.parser.last_error = str(err)
        return new

    @property
    def motor_rpm(self) -> float:
        return 0.0 if self.values is None else self.values.rpm / self.pole_pairs

    def silent(self) -> bool:
        """True when no telemetry arrived within ``telemetry_timeout`` (after a start-up grace)."""
        ref = self.values_stamp if self.values_stamp >= 0 else self._start
        return self.clock() - ref > self.telemetry_timeout
