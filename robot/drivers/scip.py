"""Hokuyo SCIP 2.0 (URG/UTM series; UTM-30LX for the vertical LRF, any SCIP 2.0 scanner for the 2D LiDAR).

The protocol (Hokuyo "Communication Protocol Specification SCIP 2.0"): ASCII commands ending in LF;
every reply echoes the command line, then a status line (2 status characters + checksum), then data
lines of at most 64 characters each followed by one checksum character, then an empty line.
Checksum of a line = (sum of its bytes) & 0x3F + 0x30. Numbers are encoded in 2, 3 or 4 characters of
6 bits each (value + 0x30).

Used here:
  ``SCIP2.0``  switch a SCIP 1.1 device to 2.0;   ``BM`` laser on;   ``QT`` laser off;
  ``GD``/``GE`` one scan (ranges / ranges + intensity), 3-character encoding;
  ``MD``/``ME`` continuous scans: ``MEssssEEEEccinn`` = start step, end step, cluster count,
  scan interval, number of scans (00 = forever); each scan arrives with status ``99``.
Ranges are in mm; values below 20 mm are error codes (no return). The UTM-30LX has 1440 steps per
revolution (0.25°), steps 0..1080, front at step 540.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from robot.drivers.vesc import Stream


def checksum(data: bytes) -> int:
    return (sum(data) & 0x3F) + 0x30


def encode_int(value: int, chars: int) -> bytes:
    out = bytearray()
    for i in reversed(range(chars)):
        out.append(((value >> (6 * i)) & 0x3F) + 0x30)
    return bytes(out)


def decode_int(data: bytes) -> int:
    v = 0
    for c in data:
        v = (v << 6) | ((c - 0x30) & 0x3F)
    return v


class ScipError(ValueError):
    """A malformed SCIP reply (bad checksum, bad status, truncated block)."""


@dataclass(frozen=True)
class ScanGeometry:
    """Step geometry of the scanner (UTM-30LX defaults)."""

    steps_per_rev: int = 1440
    first_step: int = 0
    last_step: int = 1080
    front_step: int = 540
    range_min_mm: int = 100
    range_max_mm: int = 30000

    def angle(self, step: int) -> float:
        return (step - self.front_step) * 2.0 * math.pi / self.steps_per_rev


@dataclass(frozen=True)
class ScipScan:
    timestamp_ms: int
    first_step: int
    ranges_m: np.ndarray  # float32, NaN = no return
    intensities: np.ndarray | None


def _split_data_lines(lines: list[bytes]) -> bytes:
    """Verify each data line's checksum and concatenate the payload characters."""
    out = bytearray()
    for ln in lines:
        if len(ln) < 2:
            raise ScipError(f"short data line {ln!r}")
        body, cs = ln[:-1], ln[-1]
        if checksum(body) != cs:
            raise ScipError(f"data line checksum mismatch in {ln[:12]!r}")
        out.extend(body)
    return bytes(out)


def decode_scan_block(block: list[bytes], geometry: ScanGeometry) -> ScipScan:
    """Decode one reply block (lines without LF, the empty terminator line removed).

    block[0] is the echo, block[1] the status, block[2] the timestamp, then data lines.
    """
    if len(block) < 3:
        raise ScipError("truncated scan block")
    echo, status = block[0], block[1]
    cmd = echo[:2]
    if cmd not in (b"GD", b"GE", b"MD", b"ME"):
        raise ScipError(f"not a scan reply: {echo[:2]!r}")
    if len(status) != 3 or checksum(status[:2]) != status[2]:
        raise ScipError(f"bad status line {status!r}")
    if status[:2] not in (b"00", b"99"):
        raise ScipError(f"scanner error status {status[:2].decode(errors='replace')}")
    ts_line = block[2]
    if len(ts_line) != 5 or checksum(ts_line[:4]) != ts_line[4]:
        raise ScipError("bad timestamp line")
    first, last, cluster = int(echo[2:6]), int(echo[6:10]), max(1, int(echo[10:12]))
    payload = _split_data_lines(block[3:])
    with_intensity = cmd in (b"GE", b"ME")
    per = 6 if with_intensity else 3
    n = (last - first) // cluster + 1
    if len(payload) != n * per:
        raise ScipError(f"scan payload has {len(payload)} characters, expected {n * per}")
    vals = np.frombuffer(payload, dtype=np.uint8).astype(np.int64) - 0x30
    vals = vals.reshape(n, per // 3, 3)
    decoded = (vals[..., 0] << 12) | (vals[..., 1] << 6) | vals[..., 2]
    rng_mm = decoded[:, 0].astype(np.float64)
    valid = (rng_mm >= geometry.range_min_mm) & (rng_mm <= geometry.range_max_mm)
    ranges = np.where(valid, rng_mm / 1000.0, np.nan).astype(np.float32)
    inten = decoded[:, 1].astype(np.float32) if with_intensity else None
    return ScipScan(decode_int(ts_line[:4]), first, ranges, inten)


def encode_scan_block(echo: bytes, status: bytes, timestamp_ms: int, ranges_mm, intensities=None) -> bytes:
    """Build a reply block exactly as a scanner sends it (used by the emulator and tests)."""
    chars = bytearray()
    for i, r in enumerate(ranges_mm):
        chars.extend(encode_int(int(r), 3))
        if intensities is not None:
            chars.extend(encode_int(int(intensities[i]), 3))
    out = bytearray(echo + b"\n" + status + bytes([checksum(status)]) + b"\n")
    ts = encode_int(timestamp_ms & 0xFFFFFF, 4)
    out.extend(ts + bytes([checksum(ts)]) + b"\n")
    for i in range(0, len(chars), 64):
        line = bytes(chars[i : i + 64])
        out.extend(line + bytes([checksum(line)]) + b"\n")
    out.extend(b"\n")
    return bytes(out)


class ScipDriver:
    """A SCIP 2.0 scanner on ``stream``: start continuous scanning, then :meth:`poll` for scans."""

    def __init__(
        self,
        stream: Stream,
        clock: Callable[[], float],
        geometry: ScanGeometry = ScanGeometry(),
        intensity: bool = True,
        scan_timeout: float = 0.2,
    ) -> None:
        self.stream = stream
        self.clock = clock
        self.geometry = geometry
        self.intensity = intensity
        self.scan_timeout = scan_timeout
        self._buf = bytearray()
        self.errors = 0
        self.last_error = ""
        self.last_scan_stamp = -1.0
        self._start = clock()

    def start(self) -> None:
        g = self.geometry
        cmd = b"ME" if self.intensity else b"MD"
        self.stream.write(b"BM\n")
        self.stream.write(cmd + b"%04d%04d%02d%01d%02d\n" % (g.first_step, g.last_step, 1, 0, 0))

    def stop(self) -> None:
        self.stream.write(b"QT\n")

    def poll(self) -> list[ScipScan]:
        self._buf.extend(self.stream.read(65536) or b"")
        scans = []
        while True:
            end = self._buf.find(b"\n\n")
            if end < 0:
                return scans
            raw = bytes(self._buf[: end + 1])
            del self._buf[: end + 2]
            lines = raw.split(b"\n")[:-1]
            if not lines or lines[0][:2] not in (b"GD", b"GE", b"MD", b"ME"):
                continue  # replies to BM/QT/etc.
            if len(lines) >= 2 and lines[1][:2] == b"00" and lines[0][:2] in (b"MD", b"ME"):
                continue  # the acknowledgement of a continuous-scan command carries no data
            try:
                scans.append(decode_scan_block(lines, self.geometry))
                self.last_scan_stamp = self.clock()
            except ScipError as err:
                self.errors += 1
                self.last_error = str(err)

    def angles(self, scan: ScipScan) -> np.ndarray:
        return np.array([self.geometry.angle(scan.first_step + i) for i in range(len(scan.ranges_m))])

    def silent(self) -> bool:
        ref = self.last_scan_stamp if self.last_scan_stamp >= 0 else self._start
        return self.clock() - ref > self.scan_timeout
