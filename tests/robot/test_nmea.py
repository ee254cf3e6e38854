import pytest

from robot.drivers.nmea import NmeaGnssDriver, SerialImuDriver, format_imu_line, nmea_checksum
from tests.robot.emulators import ManualClock, PtyDevice, poll_until

GGA = "GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"


def _sentence(body: str) -> bytes:
    return f"${body}*{nmea_checksum(body)}\r\n".encode()


def test_gga_fix_parses_and_bad_checksum_is_counted():
    with PtyDevice() as dev:
        port = dev.open_client()
        drv = NmeaGnssDriver(port, ManualClock(), uere_m=2.0)
        assert nmea_checksum(GGA) == "47"  # the textbook GGA example
        dev.write(_sentence("GPRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,230394,003.1,W"))
        dev.write(b"$" + GGA.encode() + b"*48\r\n")  # wrong checksum
        dev.write(_sentence(GGA))
        dev.write(b"garbage without dollar\r\n")
        dev.write(_sentence(GGA.replace("123519", "123520")))  # a last fix: everything before it was read
        fixes = []
        assert poll_until(lambda: fixes.extend(drv.poll()), lambda: len(fixes) >= 2)
        assert len(fixes) == 2
        f = fixes[0]
        assert f.lat == pytest.approx(48.1173) and f.lon == pytest.approx(11.516667, abs=1e-6)
        assert f.alt == pytest.approx(545.4) and f.quality == 1 and f.std_m == pytest.approx(1.8)
        assert drv.health.errors == 1 and "Checksum" in drv.health.last_error
        port.close()


def test_no_fix_sentence_gives_no_fix_but_keeps_receiver_alive():
    with PtyDevice() as dev:
        port = dev.open_client()
        clock = ManualClock()
        drv = NmeaGnssDriver(port, clock, timeout=0.2)
        clock.advance(0.15)
        dev.write(_sentence("GPGGA,123519,,,,,0,00,99.9,,M,,M,,"))
        fixes = []
        assert poll_until(lambda: fixes.extend(drv.poll()), lambda: drv.health.last_stamp >= 0)
        assert fixes == [] and drv.health.last_stamp == 0.15
        clock.advance(0.2)
        assert drv.poll() == [] and not drv.silent()  # 0.2 s since the no-fix sentence: alive
        clock.advance(0.01)
        assert drv.poll() == [] and drv.silent()
        port.close()


def test_imu_lines_parse_and_corrupt_lines_are_rejected():
    with PtyDevice() as dev:
        port = dev.open_client()
        clock = ManualClock(5.0)
        drv = SerialImuDriver(port, clock, timeout=0.1)
        line = format_imu_line(1000, (0.01, -0.02, 0.5), (0.1, 0.2, 9.81))
        dev.write(line)
        bad = bytearray(format_imu_line(2000, (0.0, 0.0, 0.1), (0.0, 0.0, 9.8)))
        bad[10] = ord("9") if bad[10] != ord("9") else ord("8")
        dev.write(bytes(bad))
        dev.write(b"$PIMU,1,2,3*00\r\n")
        got = []
        assert poll_until(lambda: got.extend(drv.poll()), lambda: drv.health.errors >= 2)
        assert len(got) == 1 and drv.health.errors == 2
        assert got[0].gyro == pytest.approx((0.01, -0.02, 0.5)) and got[0].accel[2] == pytest.approx(9.81)
        assert got[0].stamp == 5.0
        clock.advance(0.1)
        assert not drv.silent()
        clock.advance(0.01)
        assert drv.silent()
        port.close()
