import math
import struct

import pytest

from robot.drivers import steering_mcu as mcu
from tests.robot.emulators import ManualClock, PtyDevice, poll_until


class McuEmulator(PtyDevice):
    """Behaves like the reference firmware: applies PWM, zeroes it after 0.1 s of its time without a
    command (HOST_TIMEOUT), and sends a STATUS frame every 4 ms of its time (250 Hz)."""

    PERIOD = 0.004
    HOST_TIMEOUT = 0.1

    def __init__(self, raw_counts=2048, corrupt=False):
        super().__init__()
        self.parser = mcu.FrameParser()
        self.frames = []
        self.raw = raw_counts
        self.pwm = 0.0
        self.faults = mcu.McuFault.NONE
        self.corrupt = corrupt
        self.t = 0.0  # [s] the MCU's own clock
        self.last_cmd = 0.0
        self._due = 0.0
        self.seq = 0
        self.last_status_us = -1  # the time stamp of the last STATUS sent

    def on_bytes(self, data):
        for msg_type, seq, payload in self.parser.feed(data):
            self.frames.append((msg_type, seq, payload))
            if msg_type == mcu.MsgType.SET_PWM:
                pwm, flags = struct.unpack(">hB", payload)
                estop = bool(flags & 1)
                self.faults = (
                    (self.faults | mcu.McuFault.ESTOP) if estop else (self.faults & ~mcu.McuFault.ESTOP)
                )
                self.pwm = 0.0 if estop else pwm / 32767.0
                self.faults &= ~mcu.McuFault.HOST_TIMEOUT
                self.last_cmd = self.t

    def advance(self, dt):
        """Status frames for every 4 ms tick up to ``t + dt``, the host timeout checked at each."""
        end = self.t + dt
        while self._due <= end + 1e-9:
            self.t = self._due
            if self.t - self.last_cmd > self.HOST_TIMEOUT + 1e-9:
                self.faults |= mcu.McuFault.HOST_TIMEOUT
                self.pwm = 0.0
            if self.answering:
                self.last_status_us = int(round(self.t * 1e6)) & 0xFFFFFFFF
                st = mcu.McuStatus(self.last_status_us, self.raw, self.pwm, self.faults)
                frame = bytearray(mcu.encode_frame(mcu.MsgType.STATUS, self.seq, mcu.encode_status(st)))
                self.seq = (self.seq + 1) & 0xFF
                if self.corrupt:
                    frame[-1] ^= 0x5A
                self.write(bytes(frame))
            self._due += self.PERIOD
        self.t = end


def _status_after(dev, drv, dt=McuEmulator.PERIOD):
    """Let ``dt`` of the MCU's time pass and return the last STATUS it sent, as the driver reads it."""
    dev.step(dt)
    last = dev.last_status_us
    assert poll_until(drv.poll, lambda: drv.status is not None and drv.status.mcu_time_us == last)
    return drv.status


def _received(dev, n_pwm):
    """Wait until the MCU has ``n_pwm`` SET_PWM frames."""
    assert dev.wait_for(lambda: sum(f[0] == mcu.MsgType.SET_PWM for f in dev.frames) >= n_pwm)


def test_frame_round_trip_and_crc_check_value():
    assert mcu.crc16_ccitt(b"123456789") == 0x29B1  # CRC-16/CCITT-FALSE check value
    frame = mcu.encode_frame(mcu.MsgType.SET_PWM, 7, mcu.set_pwm_payload(-0.5, estop=True))
    assert frame[:2] == b"\xaa\x55"
    p = mcu.FrameParser()
    assert p.feed(b"\x00\xaa" + frame) == [(mcu.MsgType.SET_PWM, 7, struct.pack(">hB", -16384, 1))]
    bad = bytearray(frame)
    bad[6] ^= 1
    assert p.feed(bytes(bad)) == [] and p.errors == 1 and "CRC" in p.last_error


def test_encoder_calibration_wraps_and_scales():
    drv = mcu.SteeringMcuDriver(stream=None, clock=ManualClock(), encoder_bits=12, zero_counts=4000)
    assert drv.counts_to_angle(4000) == 0.0
    assert drv.counts_to_angle(4000 + 1024 - 4096) == pytest.approx(math.pi / 2)  # wraps through 0
    assert drv.counts_to_angle(4000 - 1024) == pytest.approx(-math.pi / 2)


def test_pwm_arrives_and_status_parses():
    with McuEmulator(raw_counts=2048 + 200) as dev:
        port = dev.open_client()
        clock = ManualClock()
        drv = mcu.SteeringMcuDriver(port, clock, encoder_bits=12, zero_counts=2048, status_timeout=0.1)
        drv.set_pwm(0.25)
        _received(dev, 1)
        assert dev.frames[0][2] == struct.pack(">hB", 8192, 0)
        st = _status_after(dev, drv)
        assert st.pwm == pytest.approx(0.25, abs=1e-4) and st.faults == mcu.McuFault.NONE
        assert drv.angle == pytest.approx(200 * 2 * math.pi / 4096)
        clock.advance(0.1)
        assert not drv.silent()
        clock.advance(0.01)
        assert drv.silent()  # nothing read for 0.11 s of the host's clock
        drv.set_pwm(0.25, estop=True)
        _received(dev, 2)
        st = _status_after(dev, drv)
        assert mcu.McuFault.ESTOP in st.faults and st.pwm == 0.0
        assert not drv.silent()
        port.close()


def test_mcu_times_out_without_commands_and_host_sees_it():
    with McuEmulator() as dev:
        port = dev.open_client()
        drv = mcu.SteeringMcuDriver(port, ManualClock())
        drv.set_pwm(0.8)
        _received(dev, 1)
        assert _status_after(dev, drv).pwm == pytest.approx(0.8, abs=1e-4)
        st = _status_after(dev, drv, 0.096)  # 0.1 s after the command: still applied
        assert st.pwm == pytest.approx(0.8, abs=1e-4) and mcu.McuFault.HOST_TIMEOUT not in st.faults
        st = _status_after(dev, drv)  # 0.104 s: the MCU gave up on the host
        assert mcu.McuFault.HOST_TIMEOUT in st.faults and st.pwm == 0.0
        drv.set_pwm(0.5)  # a fresh command clears it
        _received(dev, 2)
        st = _status_after(dev, drv)
        assert mcu.McuFault.HOST_TIMEOUT not in st.faults and st.pwm == pytest.approx(0.5, abs=1e-4)
        port.close()


def test_corrupt_frames_and_silence_are_detected():
    with McuEmulator(corrupt=True) as dev:
        port = dev.open_client()
        clock = ManualClock()
        drv = mcu.SteeringMcuDriver(port, clock, status_timeout=0.1)
        dev.step(0.02)  # six corrupt STATUS frames (0, 4, ..., 20 ms)
        assert poll_until(drv.poll, lambda: drv.parser.errors >= 6)
        assert drv.status is None and drv.parser.errors == 6 and "CRC" in drv.parser.last_error
        assert not drv.silent()  # within the start-up grace
        clock.advance(0.2)
        assert drv.silent()
        port.close()
