import math
import struct
import time

import pytest

from robot.drivers import steering_mcu as mcu
from tests.robot.emulators import PtyDevice


class McuEmulator(PtyDevice):
    """Behaves like the reference firmware: applies PWM, times out, streams STATUS at 250 Hz."""

    def __init__(self, raw_counts=2048, corrupt=False):
        super().__init__()
        self.parser = mcu.FrameParser()
        self.frames = []
        self.raw = raw_counts
        self.pwm = 0.0
        self.faults = mcu.McuFault.NONE
        self.corrupt = corrupt
        self.last_cmd = time.monotonic()
        self.last_status = 0.0
        self.seq = 0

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
                self.last_cmd = time.monotonic()

    def tick(self):
        now = time.monotonic()
        if now - self.last_cmd > 0.1:
            self.faults |= mcu.McuFault.HOST_TIMEOUT
            self.pwm = 0.0
        if self.answering and now - self.last_status >= 0.004:
            self.last_status = now
            st = mcu.McuStatus(int(now * 1e6) & 0xFFFFFFFF, self.raw, self.pwm, self.faults)
            frame = bytearray(mcu.encode_frame(mcu.MsgType.STATUS, self.seq, mcu.encode_status(st)))
            self.seq += 1
            if self.corrupt:
                frame[-1] ^= 0x5A
            self.write(bytes(frame))


def _poll_until(drv, pred, timeout=2.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        drv.poll()
        if pred():
            return True
        time.sleep(0.003)
    return False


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
    drv = mcu.SteeringMcuDriver(stream=None, clock=time.monotonic, encoder_bits=12, zero_counts=4000)
    assert drv.counts_to_angle(4000) == 0.0
    assert drv.counts_to_angle(4000 + 1024 - 4096) == pytest.approx(math.pi / 2)  # wraps through 0
    assert drv.counts_to_angle(4000 - 1024) == pytest.approx(-math.pi / 2)


def test_pwm_arrives_and_status_parses():
    with McuEmulator(raw_counts=2048 + 200) as dev:
        port = dev.open_client()
        drv = mcu.SteeringMcuDriver(port, time.monotonic, encoder_bits=12, zero_counts=2048)
        drv.set_pwm(0.25)
        assert dev.wait_for(lambda: any(f[0] == mcu.MsgType.SET_PWM for f in dev.frames))
        assert dev.frames[0][2] == struct.pack(">hB", 8192, 0)
        assert _poll_until(drv, lambda: drv.status is not None and abs(drv.status.pwm - 0.25) < 1e-3)
        assert drv.angle == pytest.approx(200 * 2 * math.pi / 4096)
        assert not drv.silent()
        drv.set_pwm(0.25, estop=True)
        assert _poll_until(drv, lambda: mcu.McuFault.ESTOP in drv.status.faults and drv.status.pwm == 0.0)
        port.close()


def test_mcu_times_out_without_commands_and_host_sees_it():
    with McuEmulator() as dev:
        port = dev.open_client()
        drv = mcu.SteeringMcuDriver(port, time.monotonic)
        drv.set_pwm(0.8)
        assert _poll_until(drv, lambda: drv.status is not None and drv.status.pwm > 0.7)
        assert _poll_until(
            drv, lambda: mcu.McuFault.HOST_TIMEOUT in drv.status.faults and drv.status.pwm == 0.0
        )
        port.close()


def test_corrupt_frames_and_silence_are_detected():
    with McuEmulator(corrupt=True) as dev:
        port = dev.open_client()
        drv = mcu.SteeringMcuDriver(port, time.monotonic, status_timeout=0.1)
        time.sleep(0.2)
        drv.poll()
        assert drv.status is None and drv.parser.errors > 0
        assert drv.silent()
        port.close()
