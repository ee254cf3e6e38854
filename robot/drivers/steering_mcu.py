"""The steering MCU link (Teensy 4.1 + Roboclaw Solo + absolute encoder): a small framed serial protocol.

The host runs the steering position loop (``robot.lowlevel``) so that gains tuned in sim are the gains
the robot runs; the MCU applies the PWM to the Roboclaw, reads the absolute encoder, enforces its own
command timeout and reports faults. The reference firmware is ``robot/drivers/firmware/steering_mcu.ino``.

Frame (all integers big-endian)::

    0xAA 0x55 | type (1) | seq (1) | len (1) | payload (len bytes) | CRC-16/CCITT-FALSE (2)

The CRC (poly 0x1021, init 0xFFFF, no reflection, no final xor) covers ``type .. payload``.

Host → MCU
  ``0x01 SET_PWM``   payload int16 pwm × 32767 (Roboclaw duty, −1..1, positive steers left),
                     uint8 flags (bit 0: e-stop — the MCU outputs zero and latches until a frame
                     without the bit arrives).
  ``0x02 PING``      empty; answered by a STATUS frame.

MCU → host (every control period, 250 Hz by default, and after each PING)
  ``0x81 STATUS``    uint32 MCU time [µs], uint16 raw encoder counts (``encoder_bits`` resolution),
                     int16 applied pwm × 32767, uint8 fault flags (:class:`McuFault`).

The MCU zeroes the PWM and sets ``HOST_TIMEOUT`` when no valid SET_PWM arrived for 100 ms.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum, IntFlag

import crcmod.predefined

from robot.drivers.vesc import Stream

_crc = crcmod.predefined.mkCrcFun("crc-ccitt-false")
SYNC = b"\xaa\x55"
MAX_LEN = 64


class MsgType(IntEnum):
    SET_PWM = 0x01
    PING = 0x02
    STATUS = 0x81


class McuFault(IntFlag):
    NONE = 0
    ENCODER = 0x01  # encoder read failed / magnet out of range
    MOTOR_DRIVER = 0x02  # Roboclaw reported an error
    HOST_TIMEOUT = 0x04  # no SET_PWM for 100 ms: output zeroed
    ESTOP = 0x08  # e-stop latched
    LIMIT = 0x10  # steering at an end stop


def crc16_ccitt(data: bytes) -> int:
    return _crc(data)


def encode_frame(msg_type: int, seq: int, payload: bytes = b"") -> bytes:
    if len(payload) > MAX_LEN:
        raise ValueError(f"MCU payload of {len(payload)} bytes exceeds {MAX_LEN}")
    body = struct.pack(">BBB", msg_type, seq & 0xFF, len(payload)) + payload
    return SYNC + body + struct.pack(">H", crc16_ccitt(body))


def set_pwm_payload(pwm: float, estop: bool = False) -> bytes:
    return struct.pack(">hB", int(round(max(-1.0, min(1.0, pwm)) * 32767)), 0x01 if estop else 0x00)


@dataclass(frozen=True)
class McuStatus:
    mcu_time_us: int
    raw_counts: int
    pwm: float
    faults: McuFault


def decode_status(payload: bytes) -> McuStatus:
    if len(payload) != 9:
        raise ValueError(f"STATUS payload must be 9 bytes, got {len(payload)}")
    t, raw, pwm, flags = struct.unpack(">IHhB", payload)
    return McuStatus(t, raw, pwm / 32767.0, McuFault(flags))


def encode_status(s: McuStatus) -> bytes:
    return struct.pack(">IHhB", s.mcu_time_us, s.raw_counts, int(round(s.pwm * 32767)), int(s.faults))


class FrameParser:
    """Incremental decoder; bad CRCs and impossible lengths are counted and skipped."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self.errors = 0
        self.last_error = ""

    def feed(self, data: bytes) -> list[tuple[int, int, bytes]]:
        self._buf.extend(data)
        out = []
        while True:
            i = self._buf.find(SYNC)
            if i < 0:
                del self._buf[: max(0, len(self._buf) - 1)]
                return out
            del self._buf[:i]
            if len(self._buf) < 5:
                return out
            n = self._buf[4]
            if n > MAX_LEN:
                self._reject(f"impossible length {n}")
                continue
            total = 5 + n + 2
            if len(self._buf) < total:
                return out
            body = bytes(self._buf[2 : 5 + n])
            crc = struct.unpack(">H", self._buf[5 + n : total])[0]
            if crc != crc16_ccitt(body):
                self._reject(f"CRC mismatch (got 0x{crc:04x}, computed 0x{crc16_ccitt(body):04x})")
                continue
            del self._buf[:total]
            out.append((body[0], body[1], body[3:]))

    def _reject(self, why: str) -> None:
        self.errors += 1
        self.last_error = why
        del self._buf[:2]


class SteeringMcuDriver:
    """Host side of the link. ``encoder_bits``/``zero_counts``/``counts_sign`` calibrate the absolute
    encoder to the virtual steering angle [rad] (left positive): angle = sign·(raw − zero)·2π/2^bits."""

    def __init__(
        self,
        stream: Stream,
        clock: Callable[[], float],
        encoder_bits: int = 12,
        zero_counts: int = 2048,
        counts_sign: int = 1,
        status_timeout: float = 0.1,
    ) -> None:
        self.stream = stream
        self.clock = clock
        self.encoder_bits = encoder_bits
        self.zero_counts = zero_counts
        self.counts_sign = counts_sign
        self.status_timeout = status_timeout
        self.parser = FrameParser()
        self.status: McuStatus | None = None
        self.status_stamp = -1.0
        self._seq = 0
        self._start = clock()

    def set_pwm(self, pwm: float, estop: bool = False) -> None:
        self.stream.write(encode_frame(MsgType.SET_PWM, self._seq, set_pwm_payload(pwm, estop)))
        self._seq = (self._seq + 1) & 0xFF

    def ping(self) -> None:
        self.stream.write(encode_frame(MsgType.PING, self._seq))
        self._seq = (self._seq + 1) & 0xFF

    def poll(self) -> McuStatus | None:
        new = None
        for msg_type, _seq, payload in self.parser.feed(self.stream.read(4096) or b""):
            if msg_type != MsgType.STATUS:
                continue
            try:
                self.status = new = decode_status(payload)
                self.status_stamp = self.clock()
            except ValueError as err:
                self.parser.errors += 1
                self.parser.last_error = str(err)
        return new

    def counts_to_angle(self, raw: int) -> float:
        full = 1 << self.encoder_bits
        d = (raw - self.zero_counts + full // 2) % full - full // 2  # wrap to ±half a turn
        return self.counts_sign * d * 2.0 * math.pi / full

    @property
    def angle(self) -> float | None:
        return None if self.status is None else self.counts_to_angle(self.status.raw_counts)

    def silent(self) -> bool:
        ref = self.status_stamp if self.status_stamp >= 0 else self._start
        return self.clock() - ref > self.status_timeout
