import numpy as np
import pytest

from perception.geometry import CameraIntrinsics, Mount
from robot import rosmsg
from robot.config import ConfigError, MountConfig
from robot.hal import CameraImage, DriveEncoder, GnssFix, ImuReading, LaserScan, SensorFrame, SteeringEncoder
from robot.logwriter import LogWriter, recorded_log_config
from robot.replay import ReplayConfig, ReplayRobot, ReplayTopics
from tests.realdata import real_data_folder

REAL = real_data_folder()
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
def test_real_husky_bag_replays_every_message_in_order():
    """Ticks of 50 ms on a log with 30 Hz IMU, 10 Hz odometry and 2.5 Hz GNSS: a tick may hold at most
    one reading of each, yet every message of the log reaches the stack, in order, to the log's end."""
    cfg = ReplayConfig(
        topics=ReplayTopics(imu="/imu/data", gnss="/fix", odom="/husky_velocity_controller/odom")
    )
    r = ReplayRobot(cfg, HUSKY)
    t = r.clock()
    stamps = {"imu": [], "gnss": [], "odom": []}
    while not r.finished:
        t += 0.05
        r.sleep_until(t)
        f = r.read()
        for k, v in stamps.items():
            if getattr(f, k) is not None:
                v.append(getattr(f, k).stamp)
    r.close()
    assert [len(stamps[k]) for k in ("imu", "odom", "gnss")] == [11865, 3952, 989]  # the log's counts
    assert all(np.all(np.diff(v) > 0) for v in stamps.values())  # in order, none twice
    assert t >= r.end_time
    imu = ReplayRobot(ReplayConfig(topics=ReplayTopics(imu="/imu/data")), HUSKY)
    imu.sleep_until(imu.clock() + 1.0)
    reading = imu.read().imu
    imu.close()
    assert reading.orientation is not None and reading.orientation_cov[0] == pytest.approx(0.001225)
    assert reading.gyro_cov[0] == pytest.approx(0.0004)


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


def _odometry_msg(ts, stamp: float, yaw: float, vx: float, vy: float, wz: float):
    from robot.rosmsg import _header, _types

    T = _types(ts)
    V, Q = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
    cov = np.zeros(36)
    cov[0], cov[35] = 0.001, 0.03
    return T["nav_msgs/msg/Odometry"](
        header=_header(T, stamp, "odom"),
        child_frame_id="base_link",
        pose=T["geometry_msgs/msg/PoseWithCovariance"](
            pose=T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=1.0, y=2.0, z=0.0),
                orientation=Q(x=0.0, y=0.0, z=np.sin(yaw / 2), w=np.cos(yaw / 2)),
            ),
            covariance=np.zeros(36),
        ),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](
            twist=T["geometry_msgs/msg/Twist"](linear=V(x=vx, y=vy, z=0.0), angular=V(x=0.0, y=0.0, z=wz)),
            covariance=cov,
        ),
    )


def test_odometry_twist_in_the_child_or_the_parent_frame():
    from robot.rosmsg import odom_from_msg, typestore_for

    ts = typestore_for(ros1=False)
    facing_north = _odometry_msg(ts, 3.0, np.pi / 2, 0.0, 2.0, 0.1)  # a world-frame velocity north
    o = odom_from_msg(facing_north, "parent")
    assert o.v == pytest.approx(2.0) and o.lateral == pytest.approx(0.0, abs=1e-12)
    assert o.pose == pytest.approx((1.0, 2.0, np.pi / 2)) and o.yaw_rate == pytest.approx(0.1)
    assert o.v_var == pytest.approx(0.001) and o.yaw_rate_var == pytest.approx(0.03)
    c = odom_from_msg(facing_north, "child")  # read as REP-105 says: that would be sideways
    assert c.v == pytest.approx(0.0) and c.lateral == pytest.approx(2.0)


def test_imu_orientation_and_gnss_covariance_round_trip():
    from robot.rosmsg import gnss_from_msg, gnss_to_msg, imu_from_msg, imu_to_msg, typestore_for

    ts = typestore_for(ros1=True)
    q = (0.0, 0.0, np.sin(0.3), np.cos(0.3))
    cov = tuple(float(x) for x in np.diag([0.01, 0.02, 0.03]).reshape(-1))
    imu = ImuReading(1.5, (0.1, 0.2, 0.3), (0.0, 0.0, 9.8), orientation=q, orientation_cov=cov, gyro_cov=cov)
    back = imu_from_msg(imu_to_msg(ts, imu), Mount())
    assert back.orientation == pytest.approx(q) and back.orientation_cov == pytest.approx(cov)
    assert back.gyro_cov == pytest.approx(cov) and back.accel_cov is None  # all zeros: unknown
    bare = imu_from_msg(imu_to_msg(ts, ImuReading(1.5, (0, 0, 0), (0, 0, 9.8))), Mount())
    assert bare.orientation is None and bare.orientation_cov is None  # REP-145: -1, not provided
    fix = GnssFix(2.0, 43.0, -79.0, 10.0, 1.0, 1, covariance=(4.0, 0.5, 0.5, 1.0))
    got = gnss_from_msg(gnss_to_msg(ts, fix))
    assert got.covariance == pytest.approx(fix.covariance) and got.std_m == pytest.approx(np.sqrt(2.5))


def test_mounts_from_the_config_else_the_logs_tf_and_stamps_off_the_log_clock(tmp_path):
    """The IMU's frame in the log's /tf_static gives its mount unless the config gives one; a header
    stamp an hour off the log time is replaced by the log time, with a warning."""
    w = LogWriter(tmp_path / "tf", "mcap")
    w.write_mounts(0.05, {"imu": Mount(0.1, -0.3, 0.5, 0.0, 0.0, np.pi / 2)})
    w.write_frame(SensorFrame(stamp=0.1, imu=ImuReading(0.1, (0.0, 0.0, 0.2), (0.0, 0.0, 9.8))))
    late = ImuReading(3600.2, (0.0, 0.0, 0.2), (0.0, 0.0, 9.8))  # its header an hour off its log time
    w._write("/imu/data", "sensor_msgs/msg/Imu", rosmsg.imu_to_msg(w.typestore, late), 0.2)
    path = w.close()
    topics = ReplayTopics(imu="/imu/data", tf="/tf_static")
    r = ReplayRobot(ReplayConfig(topics=topics), path)
    r.sleep_until(0.1)
    assert r.read().imu.mount.yaw == pytest.approx(np.pi / 2) and r.mount_sources["imu"] == "tf imu"
    with pytest.warns(UserWarning, match="off the log time"):
        r.sleep_until(0.2)
    assert r.read().imu.stamp == pytest.approx(0.2)
    r.close()
    r = ReplayRobot(ReplayConfig(topics=topics, imu_mount=MountConfig(yaw_deg=-90.0)), path)
    r.sleep_until(0.1)
    assert r.read().imu.mount.yaw == pytest.approx(-np.pi / 2) and r.mount_sources["imu"] == "config"
    r.close()


def test_readings_that_share_a_tick_wait_for_the_next_read(tmp_path):
    """Three IMU readings and one fix within one 50 ms tick: the reads hand them out one IMU reading at a
    time, in log order (the fix with the IMU reading before it); nothing is lost."""
    w = LogWriter(tmp_path / "burst", "mcap")
    for k, t in enumerate((0.010, 0.020, 0.030)):
        gnss = GnssFix(0.015, 43.0, -79.0) if k == 1 else None
        w.write_frame(SensorFrame(stamp=t, imu=ImuReading(t, (0.0, 0.0, k), (0.0, 0.0, 9.8)), gnss=gnss))
    path = w.close()
    r = ReplayRobot(ReplayConfig(topics=ReplayTopics(imu="/imu/data", gnss="/fix")), path)
    r.sleep_until(0.05)
    frames = [r.read() for _ in range(4)]
    assert [f.imu.gyro[2] if f.imu else None for f in frames] == [0.0, 1.0, 2.0, None]
    assert [f.gnss is not None for f in frames] == [True, False, False, False]
    assert r.finished
    r.close()
