"""Sensor health: unusable readings (non-finite, blind, frozen) are dropped from the frame, lost sensors are
noticed after their timeout and back with their next usable reading, gaps in a sensor's readings are
logged; every change with its time."""

import math

import numpy as np

from perception.geometry import Mount
from robot.hal import DriveEncoder, GnssFix, ImuReading, LaserScan, SensorFrame, SteeringEncoder
from robot.health import FROZEN_FALSE_ALARM, HealthConfig, Requirement, SensorMonitor, frozen_count


def scan(t, ranges):
    r = np.asarray(ranges, dtype=np.float32)
    return LaserScan(t, "lidar", -math.pi, 2 * math.pi / len(r), r, 0.1, 30.0, Mount())


def imu(t, g=0.01):
    return ImuReading(t, (0.0, 0.0, g + 1e-4 * t), (0.1, 0.0, 9.8))


def monitor(*reqs, **cfg):
    return SensorMonitor(reqs, HealthConfig(**cfg))


def test_non_finite_and_blind_readings_are_dropped_and_named():
    m = monitor(Requirement("imu", "yaw rate", "degrade"), Requirement("lidar", "obstacle stop", "stop", 0.3))
    bad = SensorFrame(
        0.0,
        imu=ImuReading(0.0, (math.nan, 0.0, 0.0), (0.0, 0.0, 9.8)),
        lidar=scan(0.0, [math.nan] * 8),
        gnss=GnssFix(0.0, math.inf, 0.0),
    )
    out = m.screen(bad, 0.0)
    assert out.imu is None and out.lidar is None and out.gnss is None
    assert m.dropped == {"imu": 1, "lidar": 1, "gnss": 1}
    good = SensorFrame(0.01, imu=imu(0.01), lidar=scan(0.01, [5.0] * 8))
    out = m.screen(good, 0.01)
    assert out.imu is good.imu and out.lidar is good.lidar


def test_a_sensor_is_lost_after_its_timeout_and_back_with_the_next_reading():
    m = monitor(Requirement("imu", "yaw rate", "degrade"), missed_periods=10, min_timeout=0.05)
    t = 0.0
    for _ in range(20):  # 100 Hz
        m.screen(SensorFrame(t, imu=imu(t)), t)
        t = round(t + 0.01, 6)
    assert not m.lost()
    last = t - 0.01
    while not m.lost():
        m.screen(SensorFrame(t), t)
        t = round(t + 0.01, 6)
    lost_at = t - 0.01
    assert math.isclose(lost_at - last, 0.1, abs_tol=0.011)  # 10 periods of 10 ms
    assert [r.sensor for r in m.lost("degrade")] == ["imu"] and m.lost("stop") == []
    m.screen(SensorFrame(t, imu=imu(t)), t)
    assert not m.lost()
    text = [cause for _, _, cause in m.log.entries]
    assert text[0].startswith("lost: no usable reading for 0.10 s") and "yaw rate" in text[0]
    assert text[1].startswith("back after")


def test_a_sensor_required_from_the_start_is_lost_without_a_first_reading():
    m = monitor(
        Requirement("lidar", "obstacle stop", "stop", 0.3, from_start=True), Requirement("imu", "x", "log")
    )
    for k in range(40):
        m.screen(SensorFrame(k * 0.01), k * 0.01)
    assert [r.sensor for r in m.lost()] == ["lidar"]  # the imu was never seen: not watched yet
    assert "no reading yet" in m.log.entries[0][2] and math.isclose(m.log.entries[0][0], 0.3, abs_tol=1e-9)


def test_frozen_readings_count_only_while_moving():
    m = monitor(Requirement("imu", "yaw rate", "degrade"), frozen_readings=3)
    same = imu(0.0)
    kept = [m.screen(SensorFrame(k * 0.01, imu=same), k * 0.01, speed=0.0).imu for k in range(10)]
    assert all(r is not None for r in kept)  # standing still, an unchanged reading is plausible
    moving = [m.screen(SensorFrame(k * 0.01, imu=same), k * 0.01, speed=1.0).imu for k in range(10, 20)]
    assert all(r is None for r in moving)  # moving, and still the same reading as ten times before
    assert m.dropped["imu"] == 10
    fresh = monitor(Requirement("imu", "yaw rate", "degrade"), frozen_readings=3)
    kept = [fresh.screen(SensorFrame(k * 0.01, imu=same), k * 0.01, speed=1.0).imu for k in range(6)]
    assert [r is not None for r in kept] == [True, True, True, False, False, False]


def test_drive_counts_that_stand_still_while_the_motor_turns_are_frozen():
    m = monitor(Requirement("drive", "speed loop", "latch", 0.5), frozen_readings=3)
    stuck = DriveEncoder(0.0, 1234, 2000.0)
    kept = [m.screen(SensorFrame(k * 0.01, drive=stuck), k * 0.01).drive for k in range(6)]
    assert [r is not None for r in kept] == [True, True, True, False, False, False]
    still = DriveEncoder(0.0, 1234, 0.0)  # counts still and no speed: a robot at rest
    m2 = monitor(Requirement("drive", "speed loop", "latch", 0.5))
    assert all(m2.screen(SensorFrame(k * 0.01, drive=still), k * 0.01).drive for k in range(10))


def test_readings_with_gaps_are_logged():
    rng = np.random.default_rng(3)
    m = monitor(Requirement("imu", "yaw rate", "degrade"), window=1.0, max_gap_share=0.2, missed_periods=50)
    t = 0.0
    for k in range(600):
        lose = 200 <= k < 400 and rng.random() < 0.5  # half the readings lost for 2 s
        m.screen(SensorFrame(t, imu=None if lose else imu(t)), t)
        t = round(t + 0.01, 6)
    causes = [(round(tt, 2), c) for tt, _, c in m.log.entries]
    assert len(causes) == 2 and not m.lost()
    assert causes[0][1].startswith("gaps:") and 2.0 <= causes[0][0] <= 3.1
    assert causes[1][1] == "readings regular again" and 4.0 <= causes[1][0] <= 5.1


def test_a_steady_sensor_seen_on_a_faster_tick_or_with_jitter_has_no_gaps():
    """A 100 Hz encoder read on a 4 ms tick (intervals of 8 and 12 ms) and a 2.5 Hz fix with 50 ms
    jitter miss nothing; the same fix with every third reading lost has gaps."""
    rng = np.random.default_rng(5)
    m = monitor(Requirement("drive", "speed loop", "latch"), Requirement("gnss", "fixes", "degrade"))
    lossy = monitor(Requirement("gnss", "fixes", "degrade"))
    fixes = [0.4 * k + rng.uniform(-0.05, 0.05) for k in range(1, 100)]
    nxt_fix, nxt_drive, lost_k = 0, 0.0, 0
    for k in range(10_000):  # 40 s of 4 ms ticks
        t = round(k * 0.004, 6)
        drive = None
        if t >= nxt_drive - 1e-9:
            drive = DriveEncoder(t, k, 100.0)
            nxt_drive = round(nxt_drive + 0.01, 6)
        fix = None
        if nxt_fix < len(fixes) and t >= fixes[nxt_fix]:
            fix = GnssFix(t, 43.0 + 1e-7 * k, -80.0, 300.0)
            nxt_fix += 1
        m.screen(SensorFrame(t, drive=drive, gnss=fix), t)
        if fix is not None:
            lost_k += 1
        lossy.screen(SensorFrame(t, gnss=fix if fix is not None and lost_k % 3 else None), t)
    assert m.log.entries == []
    assert [c for _, _, c in lossy.log.entries if c.startswith("gaps:")]


def _steering_counts(rng, n, noise, true_counts):
    """n readings of a still steering encoder: its true value (in counts) plus white noise, rounded."""
    return np.round(true_counts + noise * rng.standard_normal(n)).astype(int)


def test_frozen_count_bounds_the_repeats_of_a_healthy_dithering_encoder():
    assert frozen_count(0.0) == 0  # a reading that never dithers repeats whenever the wheel is still
    counts = [frozen_count(s) for s in (0.25, 0.5, 1.0, 2.0)]
    assert counts == sorted(counts, reverse=True) and all(c > 0 for c in counts)
    n = frozen_count(0.5)
    assert 40 <= n <= 100  # at 250 Hz, found within 0.4 s
    rng = np.random.default_rng(11)
    for offset in (0.0, 0.25, 0.5):  # wherever the true value falls between two counts
        raw = _steering_counts(rng, 200_000, 0.5, 1000.0 + offset)
        _, per_count = np.unique(raw, return_counts=True)
        assert (per_count.max() / len(raw)) ** n <= 10 * FROZEN_FALSE_ALARM  # the bound holds empirically
        runs = np.diff(np.flatnonzero(np.diff(raw) != 0))
        assert runs.max() < n  # no healthy run of repeats that long


def test_a_stuck_steering_encoder_is_frozen_and_lost_from_its_last_new_reading():
    noise, period = 0.5, 0.004
    n = frozen_count(noise)
    req = Requirement("steering", "steering loop", "latch", 0.5, frozen_after=n)
    m = monitor(req)
    rng = np.random.default_rng(4)
    raw = _steering_counts(rng, 500, noise, 10.3)  # healthy for 2 s
    t = 0.0
    for c in raw:
        m.screen(SensorFrame(t, steering=SteeringEncoder(t, c * 1e-3, int(c))), t, speed=1.0)
        t = round(t + period, 6)
    assert not m.lost() and "steering" not in m.dropped
    stuck_at, last = t - period, raw[-1]
    while not m.lost():  # the driver repeats its last reading from now on
        m.screen(SensorFrame(t, steering=SteeringEncoder(t, last * 1e-3, int(last))), t, speed=1.0)
        t = round(t + period, 6)
    assert math.isclose(t - period - stuck_at, 0.5, abs_tol=1.5 * period)  # not 0.5 s after the n-th repeat
    assert m.dropped["steering"] >= 1
    lost = [c for _, _, c in m.log.entries if c.startswith("lost")]
    assert lost and "frozen" in lost[0]
    for _ in range(250):  # stopped, the repeats are still stale: a dithering encoder changes at rest too
        m.screen(SensorFrame(t, steering=SteeringEncoder(t, last * 1e-3, int(last))), t, speed=0.0)
        t = round(t + period, 6)
    assert m.lost() and not any(c.startswith("back") for _, _, c in m.log.entries)


def test_a_steering_encoder_without_noise_may_repeat_itself():
    """Without a declared noise (the default), a still wheel's repeated counts are a still wheel."""
    for req in (
        Requirement("steering", "steering loop", "latch", 0.5),
        Requirement("steering", "steering loop", "latch", 0.5, frozen_after=frozen_count(0.0)),
    ):
        m = monitor(req, frozen_readings=3)
        enc = SteeringEncoder(0.0, 0.0123, 8)
        kept = [m.screen(SensorFrame(k * 0.004, steering=enc), k * 0.004, speed=1.0) for k in range(500)]
        assert all(f.steering is not None for f in kept) and not m.lost()
