import time

import numpy as np
import pytest

from robot.drivers import scip
from tests.robot.emulators import PtyDevice


class UtmEmulator(PtyDevice):
    """A UTM-30LX: acknowledges ME and then streams scans at 40 Hz."""

    def __init__(self, corrupt=False):
        super().__init__()
        self.lines = []
        self._partial = b""
        self.streaming = None
        self.corrupt = corrupt
        self.last = 0.0
        n = 1081
        self.ranges = (1000 + 10 * np.arange(n)) % 29000 + 100
        self.ranges[5] = 1  # an error code: no return
        self.intens = np.arange(n) % 4000

    def on_bytes(self, data):
        self._partial += data
        while b"\n" in self._partial:
            line, self._partial = self._partial.split(b"\n", 1)
            self.lines.append(line)
            if line.startswith(b"ME"):
                self.streaming = line
                self.write(line + b"\n00P\n\n")
            elif line == b"BM":
                self.write(b"BM\n00P\n\n")

    def tick(self):
        now = time.monotonic()
        if self.streaming and self.answering and now - self.last > 0.025:
            self.last = now
            echo = self.streaming[:13] + b"00"
            block = bytearray(scip.encode_scan_block(echo, b"99", int(now * 1000), self.ranges, self.intens))
            if self.corrupt:
                block[40] = ord("0") if block[40] != ord("0") else ord("1")
            self.write(bytes(block))


def test_encoding_and_checksum():
    assert scip.decode_int(scip.encode_int(123456, 4)) == 123456
    assert scip.decode_int(b"1Dh") == 5432  # example from the SCIP 2.0 specification
    assert scip.checksum(b"00") == ord("P")


def test_block_round_trip():
    ranges = np.array([100, 2000, 15, 29999])
    block = scip.encode_scan_block(b"GE000000030100", b"00", 4242, ranges, [5, 6, 7, 8])
    lines = block.split(b"\n")[:-2]
    s = scip.decode_scan_block(lines, scip.ScanGeometry())
    assert s.timestamp_ms == 4242
    np.testing.assert_allclose(s.ranges_m, [0.1, 2.0, np.nan, 29.999], rtol=1e-6)
    np.testing.assert_array_equal(s.intensities, [5, 6, 7, 8])


def test_streaming_scans_arrive_and_parse():
    with UtmEmulator() as dev:
        port = dev.open_client()
        drv = scip.ScipDriver(port, time.monotonic)
        drv.start()
        assert dev.wait_for(lambda: dev.streaming is not None)
        assert dev.lines[:2] == [b"BM", b"ME0000108001000"]
        scans = []
        end = time.monotonic() + 2.0
        while len(scans) < 3 and time.monotonic() < end:
            scans += drv.poll()
            time.sleep(0.01)
        assert len(scans) >= 3 and drv.errors == 0
        s = scans[-1]
        assert len(s.ranges_m) == 1081 and np.isnan(s.ranges_m[5])
        assert s.ranges_m[0] == pytest.approx(1.1)
        np.testing.assert_array_equal(s.intensities[:4], [0, 1, 2, 3])
        ang = drv.angles(s)
        assert ang[540] == 0.0 and ang[0] == pytest.approx(-3 * np.pi / 4)
        assert not drv.silent()
        port.close()


def test_corrupt_scans_are_rejected_and_silence_detected():
    with UtmEmulator(corrupt=True) as dev:
        port = dev.open_client()
        drv = scip.ScipDriver(port, time.monotonic, scan_timeout=0.15)
        drv.start()
        end = time.monotonic() + 0.4
        got = []
        while time.monotonic() < end:
            got += drv.poll()
            time.sleep(0.01)
        assert got == [] and drv.errors > 0 and "checksum" in drv.last_error
        assert drv.silent()
        port.close()
