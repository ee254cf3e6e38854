from pathlib import Path

import numpy as np
import pytest

from perception.geometry import CameraIntrinsics, Mount
from robot.config import ConfigError
from robot.hal import CameraImage, DriveEncoder, GnssFix, ImuReading, LaserScan, SensorFrame, SteeringEncoder
from robot.logwriter import LogWriter, recorded_log_config
from robot.replay import ReplayConfig, ReplayRobot, ReplayTopics

REAL = Path(__file__).resolve().parents[3] / "shared" / "realdata"
HUSKY = REAL / "robot_localization_test1_husky.bag"


def _frames(n=20):
    intr = CameraIntrinsics.from_fov(32, 24, 90.0)
    mount = Mount(0.95, 0.0, 1.0, 0.0, 0.5, 0.0)
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        t = 0.05 * (i + 1)
        cams = ()
        if i % 2 == 0:
            cams = (
                CameraImage(
                    t,
                    "front",
                    rng.integers(0, 255, (24, 32, 3), dtype=np.uint8),
                    intr,
                    mount,
                    depth=rng.uniform(0.5, 8, (24, 32)).astype(np.float32),
                ),
            )
        scan = LaserScan(
            t,
            "lidar",
            -np.pi,
            np.radians(0.5),
            rng.uniform(1, 20, 720).astype(np.float32),
            0.1,
            30.0,
            Mount(0.6, 0, 1.08),
        )
        out.append(
            SensorFrame(
                stamp=t,
                cameras=cams,
                lidar=scan,
                imu=ImuReading(t, (0.0, 0.01, 0.1 * i), (0.2, 0.0, 9.81)),
                gnss=GnssFix(t, 43.0 + 1e-6 * i, -79.0, 100.0, 0.5, 1) if i % 5 == 0 else None,
                drive=DriveEncoder(t, 1000 * i, 300.0 + i),
                steering=SteeringEncoder(t, 0.01 * i),
            )
        )
    return out


@pytest.mark.parametrize("fmt,name", [("mcap", "run_mcap"), ("sqlite3", "run_db3"), ("rosbag1", "run.bag")])
def test_written_log_replays_frame_for_frame(tmp_path, fmt, name):
    frames = _frames()
    w = LogWriter(tmp_path / name, fmt)
    for f in frames:
        w.write_frame(f)
    path = w.close()
    assert not (tmp_path / (name + ".part")).exists()
    cfg = recorded_log_config(depth_names=("front",))
    with pytest.warns(UserWarning, match="/lrf/scan"):  # this run had no LRF
        robot = ReplayRobot(cfg, path)
    got = []
    for f in frames:
        robot.sleep_until(f.stamp)
        got.append(robot.read())
    robot.close()
    for a, b in zip(frames, got):
        assert b.imu.gyro == pytest.approx(a.imu.gyro) and b.imu.stamp == pytest.approx(a.imu.stamp, abs=1e-9)
        np.testing.assert_allclose(b.lidar.ranges, a.lidar.ranges, rtol=1e-6)
        assert b.drive.position_counts == a.drive.position_counts and b.drive.rpm == pytest.approx(
            a.drive.rpm
        )
        assert b.steering.angle == pytest.approx(a.steering.angle)
        assert (a.gnss is None) == (b.gnss is None)
        if a.gnss is not None:
            assert b.gnss.lat == pytest.approx(a.gnss.lat, abs=1e-12) and b.gnss.std_m == pytest.approx(0.5)
        assert len(a.cameras) == len(b.cameras)
        if a.cameras:
            ca, cb = a.cameras[0], b.cameras[0]
            np.testing.assert_array_equal(ca.image, cb.image)
            np.testing.assert_allclose(cb.depth, ca.depth)
            assert cb.intrinsics.fx == pytest.approx(ca.intrinsics.fx)
            assert cb.extrinsics.pitch == pytest.approx(
                ca.extrinsics.pitch
            ) and cb.extrinsics.z == pytest.approx(1.0)


def test_missing_topic_is_named_and_optional_topics_degrade(tmp_path):
    w = LogWriter(tmp_path / "log", "mcap")
    for f in _frames(3):
        w.write_frame(f)
    path = w.close()
    with pytest.raises(ConfigError, match="/nope"):
        ReplayRobot(ReplayConfig(topics=ReplayTopics(imu="/imu/data", gnss="/nope")), path)
    with pytest.warns(UserWarning, match="/nope"):
        r = ReplayRobot(
            ReplayConfig(topics=ReplayTopics(imu="/imu/data", gnss="/nope"), optional=("/nope",)), path
        )
    r.sleep_until(1.0)
    assert r.read().imu is not None
    r.close()


def test_missing_and_corrupt_logs_fail_clearly(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        ReplayRobot(ReplayConfig(topics=ReplayTopics(imu="/imu")), tmp_path / "none.bag")
    bad = tmp_path / "bad.bag"
    bad.write_bytes(b"#ROSBAG V2.0\n" + b"\x00" * 100)
    with pytest.raises(ConfigError, match=r"bad\.bag"):
        ReplayRobot(ReplayConfig(topics=ReplayTopics(imu="/imu")), bad)


@pytest.mark.skipif(not HUSKY.exists(), reason=f"real data not found at {REAL}")
def test_real_husky_bag_replays(tmp_path):
    cfg = ReplayConfig(
        topics=ReplayTopics(imu="/imu/data", gnss="/fix", odom="/husky_velocity_controller/odom")
    )
    r = ReplayRobot(cfg, HUSKY)
    t0 = r.clock()
    n = {"imu": 0, "gnss": 0, "odom": 0}
    t = t0
    while t < t0 + 20.0:
        t += 0.05
        r.sleep_until(t)
        f = r.read()
        for k in n:
            n[k] += getattr(f, k) is not None
    r.close()
    # ~30 Hz IMU, ~10 Hz odometry, ~2.5 Hz GNSS: at most one of each per 50 ms read
    assert n["imu"] > 350 and n["odom"] > 150 and n["gnss"] > 30


@pytest.mark.skipif(not HUSKY.exists(), reason=f"real data not found at {REAL}")
def test_truncated_real_bag_degrades_or_fails_clearly(tmp_path):
    cut = tmp_path / "cut.bag"
    cut.write_bytes(HUSKY.read_bytes()[:400_000])
    try:
        r = ReplayRobot(ReplayConfig(topics=ReplayTopics(imu="/imu/data")), cut)
    except ConfigError as err:
        assert "cut.bag" in str(err)
        return
    r.sleep_until(r.clock() + 1e6)
    r.close()
    assert r.finished
