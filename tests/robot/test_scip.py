import numpy as np
import pytest

from robot.drivers import scip
from tests.robot.emulators import ManualClock, PtyDevice, collect, poll_until


class UtmEmulator(PtyDevice):
    """A UTM-30LX: acknowledges ME, then sends one scan per 25 ms of its time (40 Hz) while streaming."""

    PERIOD = 0.025

    def __init__(self, corrupt=False):
        super().__init__()
        self.lines = []
        self._partial = b""
        self.streaming = None
        self.corrupt = corrupt
        self.t = 0.0  # [s] the scanner's own clock
        self._due = 0.0
        self.sent = 0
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
            elif line == b"QT":
                self.streaming = None
                self.write(b"QT\n00P\n\n")

    def advance(self, dt):
        self.t += dt
        while self.streaming and self._due <= self.t + 1e-9:
            if self.answering:
                echo = self.streaming[:13] + b"00"
                stamp = int(round(self._due * 1000))
                block = bytearray(scip.encode_scan_block(echo, b"99", stamp, self.ranges, self.intens))
                if self.corrupt:
                    block[40] = ord("0") if block[40] != ord("0") else ord("1")
                self.write(bytes(block))
                self.sent += 1
            self._due += self.PERIOD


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
        clock = ManualClock()
        drv = scip.ScipDriver(port, clock, scan_timeout=0.2)
        drv.start()
        assert dev.wait_for(lambda: dev.streaming is not None)
        assert dev.lines[:2] == [b"BM", b"ME0000108001000"]
        dev.step(0.06)  # scans at 0, 25 and 50 ms of the scanner's time
        assert dev.sent == 3
        scans = collect(drv.poll, 3)
        assert len(scans) == 3 and drv.errors == 0
        assert [s.timestamp_ms for s in scans] == [0, 25, 50]
        s = scans[-1]
        assert len(s.ranges_m) == 1081 and np.isnan(s.ranges_m[5])
        assert s.ranges_m[0] == pytest.approx(1.1)
        np.testing.assert_array_equal(s.intensities[:4], [0, 1, 2, 3])
        ang = drv.angles(s)
        assert ang[540] == 0.0 and ang[0] == pytest.approx(-3 * np.pi / 4)
        clock.advance(0.2)
        assert not drv.silent()  # the last scan arrived at t = 0 of the driver's clock
        clock.advance(0.01)
        assert drv.silent()
        dev.step(0.025)
        assert collect(drv.poll, 1) and not drv.silent()
        drv.stop()
        assert dev.wait_for(lambda: dev.streaming is None)
        port.close()


def test_corrupt_scans_are_rejected_and_silence_detected():
    with UtmEmulator(corrupt=True) as dev:
        port = dev.open_client()
        clock = ManualClock()
        drv = scip.ScipDriver(port, clock, scan_timeout=0.15)
        drv.start()
        assert dev.wait_for(lambda: dev.streaming is not None)
        dev.step(0.1)  # four corrupt scans
        got = []
        assert poll_until(lambda: got.extend(drv.poll()), lambda: drv.errors >= 4)
        assert got == [] and drv.errors == 4 and "checksum" in drv.last_error
        assert not drv.silent()  # no scan yet, but within the start-up grace
        clock.advance(0.2)
        assert drv.silent()
        port.close()
