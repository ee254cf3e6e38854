import struct
import time

import pytest

from robot.drivers import vesc
from tests.robot.emulators import PtyDevice


class VescEmulator(PtyDevice):
    """Answers COMM_GET_VALUES with its state; records set-points."""

    def __init__(self, corrupt: bool = False):
        super().__init__()
        self.parser = vesc.PacketParser()
        self.commands: list[bytes] = []
        self.corrupt = corrupt
        self.rpm = 7000.0
        self.last_command_time = time.monotonic()

    def on_bytes(self, data):
        for payload in self.parser.feed(data):
            self.commands.append(payload)
            self.last_command_time = time.monotonic()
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


def test_set_points_arrive_byte_correct_and_telemetry_parses():
    with VescEmulator() as dev:
        port = dev.open_client()
        drv = vesc.VescDriver(port, time.monotonic, pole_pairs=7, telemetry_rate_hz=100.0)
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
        got = None
        end = time.monotonic() + 2.0
        while got is None and time.monotonic() < end:
            got = drv.poll()
            time.sleep(0.005)
        assert got is not None
        assert got.v_in == pytest.approx(46.8) and got.tachometer == 1234 and got.fault == "NONE"
        assert drv.motor_rpm == pytest.approx(1000.0)
        assert not drv.silent()
        port.close()


def test_keepalive_resends_the_last_set_point_within_the_vesc_timeout():
    with VescEmulator() as dev:
        port = dev.open_client()
        drv = vesc.VescDriver(port, time.monotonic, keepalive=0.05, telemetry_rate_hz=1.0)
        drv.set_current(2.0)
        t_end = time.monotonic() + 0.4
        while time.monotonic() < t_end:
            drv.poll()
            time.sleep(0.01)
        sets = [c for c in dev.commands if c[0] == vesc.CommPacketId.COMM_SET_CURRENT]
        assert len(sets) >= 5  # one every 50 ms, well inside the firmware's 1 s app timeout
        assert all(c == vesc.cmd_set_current(2.0) for c in sets)
        port.close()


def test_corrupt_telemetry_and_a_silent_device_are_detected():
    with VescEmulator(corrupt=True) as dev:
        port = dev.open_client()
        drv = vesc.VescDriver(port, time.monotonic, telemetry_rate_hz=100.0, telemetry_timeout=0.2)
        t_end = time.monotonic() + 0.4
        while time.monotonic() < t_end:
            assert drv.poll() is None
            time.sleep(0.01)
        assert drv.parser.errors > 0 and drv.values is None
        assert drv.silent()
        port.close()
