import struct

import pytest

from robot.drivers import vesc
from tests.robot.emulators import ManualClock, PtyDevice, poll_until


class VescEmulator(PtyDevice):
    """Answers COMM_GET_VALUES with its state; records set-points."""

    def __init__(self, corrupt: bool = False):
        super().__init__()
        self.parser = vesc.PacketParser()
        self.commands: list[bytes] = []
        self.corrupt = corrupt
        self.rpm = 7000.0

    def on_bytes(self, data):
        for payload in self.parser.feed(data):
            self.commands.append(payload)
            if payload[0] == vesc.CommPacketId.COMM_GET_VALUES and self.answering:
                vals = vesc.VescValues(
                    temp_fet=31.5,
                    temp_motor=40.2,
                    avg_motor_current=3.25,
                    avg_input_current=1.5,
                    avg_id=0.0,
                    avg_iq=3.2,
                    duty_now=0.125,
                    rpm=self.rpm,
                    v_in=46.8,
                    amp_hours=0.01,
                    amp_hours_charged=0.0,
                    watt_hours=0.5,
                    watt_hours_charged=0.0,
                    tachometer=1234,
                    tachometer_abs=1300,
                    fault_code=0,
                )
                frame = bytearray(vesc.encode_packet(vesc.encode_values(vals)))
                if self.corrupt:
                    frame[-3] ^= 0xFF  # break the CRC
                self.write(bytes(frame))


def test_packet_round_trip_and_known_crc():
    assert vesc.crc16(b"123456789") == 0x31C3  # CRC-16/XMODEM check value
    payload = vesc.cmd_set_current(12.5)
    assert payload == bytes([6]) + struct.pack(">i", 12500)
    frame = vesc.encode_packet(payload)
    assert frame[0] == 0x02 and frame[1] == len(payload) and frame[-1] == 0x03
    p = vesc.PacketParser()
    # garbage, then the frame split across two reads
    assert p.feed(b"\x55\x10" + frame[:4]) == []
    assert p.feed(frame[4:]) == [payload]
    long_payload = bytes([0]) + bytes(300)
    assert vesc.PacketParser().feed(vesc.encode_packet(long_payload)) == [long_payload]


def test_bad_crc_is_rejected_and_counted():
    frame = bytearray(vesc.encode_packet(vesc.cmd_set_duty(0.5)))
    frame[-3] ^= 0x01
    p = vesc.PacketParser()
    assert p.feed(bytes(frame)) == []
    assert p.errors == 1 and "CRC" in p.last_error
    # the parser resynchronises: the next good frame still comes through
    assert p.feed(vesc.encode_packet(vesc.cmd_alive())) == [vesc.cmd_alive()]


def _sent(dev, cmd_id) -> list[bytes]:
    return [c for c in dev.commands if c[0] == cmd_id]


def test_set_points_arrive_byte_correct_and_telemetry_parses():
    with VescEmulator() as dev:
        port = dev.open_client()
        clock = ManualClock()
        drv = vesc.VescDriver(port, clock, pole_pairs=7, telemetry_rate_hz=100.0, telemetry_timeout=0.2)
        drv.set_current(-4.2)
        drv.set_duty(0.25)
        drv.set_brake(3.0)
        drv.set_rpm(1000.0)
        assert dev.wait_for(lambda: len(dev.commands) >= 4)
        assert dev.commands[:4] == [
            bytes([6]) + struct.pack(">i", -4200),
            bytes([5]) + struct.pack(">i", 25000),
            bytes([7]) + struct.pack(">i", 3000),
            bytes([8]) + struct.pack(">i", 7000),
        ]
        got = []
        assert poll_until(lambda: got.append(drv.poll()), lambda: any(got))  # one request, its answer
        values = next(v for v in got if v is not None)
        assert values.v_in == pytest.approx(46.8) and values.tachometer == 1234 and values.fault == "NONE"
        assert drv.motor_rpm == pytest.approx(1000.0)
        assert len(_sent(dev, vesc.CommPacketId.COMM_GET_VALUES)) == 1  # the clock did not move
        clock.advance(0.2)
        assert not drv.silent()  # telemetry at t = 0, the timeout is 0.2 s
        clock.advance(0.01)
        assert drv.silent()
        port.close()


def test_keepalive_resends_the_last_set_point_within_the_vesc_timeout():
    with VescEmulator() as dev:
        port = dev.open_client()
        clock = ManualClock()
        drv = vesc.VescDriver(port, clock, keepalive=0.25, telemetry_rate_hz=0.5)
        drv.set_current(2.0)
        drv.poll()  # t = 0: nothing to resend yet (only the first telemetry request)
        for _ in range(4):  # 1 s in steps of half the keep-alive: a resend every other step
            clock.advance(0.125)
            drv.poll()
        sets = vesc.CommPacketId.COMM_SET_CURRENT
        assert dev.wait_for(lambda: len(_sent(dev, sets)) >= 1 + 2)
        clock.advance(0.125)
        drv.poll()  # 0.625 s: 0.125 s since the last resend
        clock.advance(0.125)
        drv.poll()  # 0.75 s: due again
        assert dev.wait_for(lambda: len(_sent(dev, sets)) >= 1 + 3)
        assert _sent(dev, sets) == [vesc.cmd_set_current(2.0)] * 4  # every 0.25 s, inside the 1 s app timeout
        assert len(_sent(dev, vesc.CommPacketId.COMM_GET_VALUES)) == 1  # 0.5 Hz: only the one at t = 0
        port.close()


def test_corrupt_telemetry_and_a_silent_device_are_detected():
    with VescEmulator(corrupt=True) as dev:
        port = dev.open_client()
        clock = ManualClock()
        drv = vesc.VescDriver(port, clock, telemetry_rate_hz=100.0, telemetry_timeout=0.2)
        assert poll_until(drv.poll, lambda: drv.parser.errors > 0)  # the answer to the request at t = 0
        assert drv.values is None and "CRC" in drv.parser.last_error
        assert not drv.silent()  # still within the start-up grace
        clock.advance(0.25)
        assert drv.poll() is None and drv.values is None
        assert drv.silent()
        port.close()
