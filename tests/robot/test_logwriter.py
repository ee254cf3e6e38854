"""Logs a ROS 2 user can play: every sensor frame on /tf_static with the static-TF QoS, final file names,
wall-clock stamps, compression; read back with rosbags (what ``ros2 bag`` and the replay backend read)."""

from __future__ import annotations

import numpy as np
import pytest

from perception.geometry import CameraIntrinsics, Mount
from robot.config import ConfigError, RobotConfig
from robot.hal import CameraImage, DriveEncoder, ImuReading, SensorFrame, SteeringEncoder
from robot.logwriter import LogWriter, check_options, recorded_log_config, sensor_frames
from robot.replay import ReplayRobot

FRAMES = {"left", "right", "lidar", "lrf", "imu", "gnss"}


def _frames(n=12):
    intr = CameraIntrinsics.from_fov(32, 24, 90.0)
    img = np.zeros((24, 32, 3), np.uint8)
    img[8:16] = 200  # a compressible picture: a bright band
    out = []
    for i in range(n):
        t = 0.1 * i
        cams = (
            (CameraImage(t, "left", img, intr, Mount(0.5, 0.26, 1.0, 0.0, 0.49, 1.57)),) if i % 2 == 0 else ()
        )
        out.append(
            SensorFrame(
                stamp=t,
                cameras=cams,
                imu=ImuReading(t, (0.0, 0.0, 0.01 * i), (0.0, 0.0, 9.81), Mount(0.4, 0.0, 0.4)),
                drive=DriveEncoder(t, 100 * i, 50.0),
                steering=SteeringEncoder(t, 0.0),
            )
        )
    return out


def _write(path, fmt="mcap", **kw):
    w = LogWriter(path, fmt, **kw)
    for f in _frames():
        w.write_frame(f)
    return w.close()


def _read(path):
    """(connections by topic, [(topic, log time [ns], message)])."""
    from rosbags.highlevel import AnyReader

    from robot import rosmsg

    with AnyReader([path], default_typestore=rosmsg.typestore_for(path.suffix == ".bag")) as r:
        conns = {c.topic: c for c in r.connections}
        msgs = [(c.topic, t, r.deserialize(raw, c.msgtype)) for c, t, raw in r.messages()]
    return conns, msgs


@pytest.mark.parametrize("fmt, name", [("mcap", "run"), ("sqlite3", "run"), ("rosbag1", "run.bag")])
def test_tf_static_holds_every_sensor_frame_once_with_static_qos(tmp_path, fmt, name):
    cfg = RobotConfig()
    path = _write(tmp_path / name, fmt, mounts=sensor_frames(cfg))
    conns, msgs = _read(path)
    tf = [m for topic, _, m in msgs if topic == "/tf_static"]
    assert len(tf) == 1 and msgs[0][0] == "/tf_static"  # one message, before everything else
    trs = {tr.child_frame_id: tr for tr in tf[0].transforms}
    assert set(trs) == FRAMES and {tr.header.frame_id for tr in trs.values()} == {"base_link"}
    lrf = trs["lrf"].transform
    assert (lrf.translation.x, lrf.translation.z) == pytest.approx((cfg.sensors.lrf.mount.x, 1.30))
    ext = conns["/tf_static"].ext
    if fmt == "rosbag1":
        assert ext.latching == 1
    else:
        (qos,) = ext.offered_qos_profiles
        assert (qos.durability.name, qos.reliability.name, qos.history.name, qos.depth) == (
            "TRANSIENT_LOCAL",
            "RELIABLE",
            "KEEP_LAST",
            1,
        )
    # the frame ids the messages carry are the frames of the tree
    ids = {m.header.frame_id for topic, _, m in msgs if topic != "/tf_static"}
    assert ids - {"base_link"} <= FRAMES


def test_the_log_has_its_final_names_and_nothing_else_is_left(tmp_path):
    path = _write(tmp_path / "rec")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rec"]
    assert sorted(p.name for p in path.iterdir()) == ["metadata.yaml", "rec.mcap"]
    assert "rec.mcap" in (path / "metadata.yaml").read_text()
    again = _write(tmp_path / "rec")  # replaced
    assert sorted(p.name for p in again.iterdir()) == ["metadata.yaml", "rec.mcap"]
    w = LogWriter(tmp_path / "dropped")
    w.write_frame(_frames(1)[0])
    w.discard()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rec"]


def test_stamps_carry_the_clock_offset_and_replay_on_it(tmp_path):
    offset = 1_782_048_131.0  # 2026-06-21 13:22:11 UTC
    path = _write(tmp_path / "wall", mounts=sensor_frames(RobotConfig()), clock_offset=offset)
    _, msgs = _read(path)
    imu = [(t, m) for topic, t, m in msgs if topic == "/imu/data"]
    assert imu[0][0] == int(offset * 1e9) and imu[3][0] == int(round((offset + 0.3) * 1e9))
    h = imu[3][1].header.stamp
    assert h.sec == int(offset) and h.nanosec == pytest.approx(3e8, abs=500)  # float64 at 1.8e9 s: 0.24 µs
    robot = ReplayRobot(recorded_log_config(("left",)), path)
    assert robot.clock() == pytest.approx(offset)
    robot.sleep_until(offset + 0.35)
    assert robot.read().imu.gyro[2] == pytest.approx(0.03)
    robot.close()


@pytest.mark.parametrize(
    "fmt, name, compress", [("mcap", "z", "zstd"), ("sqlite3", "z", "zstd"), ("rosbag1", "z.bag", "lz4")]
)
def test_compressed_logs_read_back_the_same_messages(tmp_path, fmt, name, compress):
    plain = _write(tmp_path / "plain" / name, fmt)
    packed = _write(tmp_path / "packed" / name, fmt, compress=compress)
    _, a = _read(plain)
    _, b = _read(packed)
    assert [(t, topic) for topic, t, _ in a] == [(t, topic) for topic, t, _ in b]
    imgs = [m for topic, _, m in b if topic.endswith("image_raw")]
    assert imgs and np.asarray(imgs[0].data).reshape(24, 32, 3)[10, 5, 0] == 200

    def size(p):
        return sum(f.stat().st_size for f in p.rglob("*")) if p.is_dir() else p.stat().st_size

    assert size(packed) < size(plain)
    if fmt == "mcap":
        from rosbags.rosbag2 import Reader

        with Reader(packed) as r:
            assert not r.compression_mode  # compressed chunks inside the MCAP, not the whole file
        assert b"zstd" in next(packed.glob("*.mcap")).read_bytes()


def test_options_are_checked_before_anything_is_written(tmp_path):
    check_options("mcap", "zstd")
    with pytest.raises(ConfigError, match="'lz4' does not apply to mcap"):
        check_options("mcap", "lz4")
    with pytest.raises(ConfigError, match="'zstd' does not apply to rosbag1"):
        LogWriter(tmp_path / "x.bag", "rosbag1", compress="zstd")
    with pytest.raises(ConfigError, match="'zip' is not one of"):
        check_options("zip")
    assert list(tmp_path.iterdir()) == []


def test_a_recorded_log_maps_only_topics_the_writer_writes(tmp_path):
    """No /odom: the writer writes none, so replaying its log reports no missing topic."""
    path = _write(tmp_path / "log", mounts=sensor_frames(RobotConfig()))
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        robot = ReplayRobot(recorded_log_config(("left",)), path)
    missing = {str(w.message).split(" topic ")[1].split(" ")[0] for w in caught}
    robot.close()
    assert "/odom" not in missing and missing == {"/scan", "/lrf/scan", "/fix"}  # not in this small log
