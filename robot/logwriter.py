"""Write :class:`robot.hal.SensorFrame` s to a ROS log (rosbag2 with MCAP or sqlite3 storage, or rosbag1),
so that a sim run replays through the replay backend exactly as a robot log would (``spr record``), and
plays in ROS 2 (``ros2 bag play``) with its TF tree.

Topics written (the default :class:`robot.replay.ReplayTopics` for such logs is :func:`default_topics`):
``/camera/<name>/image_raw`` + ``/camera/<name>/camera_info`` (+ ``/camera/<name>/depth`` when
present), ``/scan`` (LiDAR), ``/lrf/scan``, ``/imu/data``, ``/fix``, ``/joint_states`` (drive motor and
steering encoders), and ``/tf_static``: one message at the start of the log with every sensor frame
under ``base_link`` (the cameras by name, ``lidar``, ``lrf``, ``imu``, ``gnss``; the frame ids the
messages carry), offered with the QoS a ROS 2 static-TF listener asks for (reliable, transient local,
keep last 1; a latched connection in rosbag1).

Time stamps: a frame's stamps plus ``clock_offset`` [s], so that a sim run (whose clock starts at 0) is
written at the wall-clock time it stands for; a robot's frames are written as they are (offset 0).

Compression (``compress``): ``zstd`` for rosbag2 (MCAP: compressed chunks, as ``ros2 bag record
--storage mcap`` writes them; sqlite3: the database file, as ``--compression-mode file``), ``lz4`` or
``bz2`` chunks for rosbag1.

The log is built under a temporary folder beside ``path`` and moved into place by :meth:`LogWriter.close`,
with its final names (a rosbag2 folder ``run`` holds ``run.mcap``); :meth:`LogWriter.discard` drops it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import shutil
import tempfile
from pathlib import Path

from perception.geometry import Mount
from robot import rosmsg
from robot.config import ConfigError, RobotConfig
from robot.hal import SensorFrame
from robot.replay import ReplayConfig, ReplayTopics

FORMATS = ("mcap", "sqlite3", "rosbag1")
COMPRESSIONS = {"mcap": ("none", "zstd"), "sqlite3": ("none", "zstd"), "rosbag1": ("none", "lz4", "bz2")}


def default_topics(camera_names=("front",), depth_names=()) -> ReplayTopics:
    """The topic map of a log this module wrote (the sensors that were enabled)."""
    return ReplayTopics(
        cameras={n: f"/camera/{n}/image_raw" for n in camera_names},
        camera_info={n: f"/camera/{n}/camera_info" for n in camera_names},
        depth={n: f"/camera/{n}/depth" for n in depth_names},
        lidar="/scan",
        lrf="/lrf/scan",
        imu="/imu/data",
        gnss="/fix",
        joints="/joint_states",
        tf="/tf_static",
    )


def recorded_log_config(camera_names=("front",), depth_names=(), **kw) -> ReplayConfig:
    """Replay config for a log this module wrote: every topic mapped, each optional (a run may lack
    e.g. the LRF when it was disabled)."""
    topics = default_topics(camera_names, depth_names)
    names = [v for v in topics.model_dump().values() if isinstance(v, str) and v]
    names += [t for d in (topics.cameras, topics.camera_info, topics.depth) for t in d.values()]
    return ReplayConfig(topics=topics, optional=tuple(names), **kw)


def sensor_frames(cfg: RobotConfig) -> dict[str, Mount]:
    """Every enabled sensor's frame in ``base_link``, named as the messages name them."""
    s = cfg.sensors
    frames = {c.name: c.mount.to_mount() for c in s.cameras if c.enabled}
    if s.lidar.enabled:
        frames["lidar"] = s.lidar.mount.to_mount()
    if s.lrf.enabled:
        frames["lrf"] = s.lrf.mount.to_mount()
    if s.imu.enabled:
        frames["imu"] = s.imu.mount.to_mount()
    if s.gnss.enabled:
        frames["gnss"] = s.gnss.mount.to_mount()
    return frames


def _static_tf_qos():
    """What ``tf2_ros.StaticTransformBroadcaster`` offers: reliable, transient local, keep last 1."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    infinite = QosTime(sec=9223372036, nsec=854775807)  # RMW_DURATION_INFINITE
    return Qos(
        history=QosHistory.KEEP_LAST,
        depth=1,
        reliability=QosReliability.RELIABLE,
        durability=QosDurability.TRANSIENT_LOCAL,
        deadline=infinite,
        lifespan=infinite,
        liveliness=QosLiveliness.AUTOMATIC,
        liveliness_lease_duration=infinite,
        avoid_ros_namespace_conventions=False,
    )


def check_options(fmt: str, compress: str = "none") -> None:
    """ConfigError unless ``fmt`` is a log format and ``compress`` one of its compressions."""
    if fmt not in FORMATS:
        raise ConfigError(f"log format {fmt!r} is not one of {', '.join(FORMATS)}")
    if compress not in COMPRESSIONS[fmt]:
        raise ConfigError(
            f"compression {compress!r} does not apply to {fmt} logs (choose {', '.join(COMPRESSIONS[fmt])})"
        )


class LogWriter:
    """``fmt``: 'mcap' (rosbag2 + MCAP, default), 'sqlite3' (rosbag2) or 'rosbag1' (``.bag``);
    ``mounts``: the sensor frames for ``/tf_static`` (:func:`sensor_frames`; without them, the mounts the
    first frame carries); ``clock_offset`` [s] added to every stamp; ``compress``: see the module doc."""

    def __init__(
        self,
        path: str | Path,
        fmt: str = "mcap",
        mounts: dict[str, Mount] | None = None,
        clock_offset: float = 0.0,
        compress: str = "none",
    ) -> None:
        check_options(fmt, compress)
        self.path = Path(path)
        self.fmt = fmt
        self.clock_offset = float(clock_offset)
        self._mounts = None if mounts is None else dict(mounts)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._dir = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.", suffix=".part", dir=self.path.parent))
        self._tmp = self._dir / self.path.name
        if fmt == "rosbag1":
            from rosbags.rosbag1 import Writer

            self.typestore = rosmsg.typestore_for(ros1=True)
            self._writer = Writer(self._tmp)
            if compress != "none":
                self._writer.set_compression(Writer.CompressionFormat[compress.upper()])
            self._serialize = self.typestore.serialize_ros1
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer
            from rosbags.rosbag2.enums import CompressionFormat, CompressionMode

            self.typestore = rosmsg.typestore_for(ros1=False)
            plugin = StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3
            self._writer = Writer(self._tmp, version=9, storage_plugin=plugin)
            if compress == "zstd":
                mode = CompressionMode.STORAGE if fmt == "mcap" else CompressionMode.FILE
                self._writer.set_compression(mode, CompressionFormat.ZSTD)
            self._serialize = self.typestore.serialize_cdr
        self._writer.open()
        self._conns: dict[str, object] = {}
        self._mounts_written = False

    def _connection(self, topic: str, msgtype: str):
        conn = self._conns.get(topic)
        if conn is None:
            kw = {}
            if topic == "/tf_static":
                kw = (
                    {"latching": 1} if self.fmt == "rosbag1" else {"offered_qos_profiles": [_static_tf_qos()]}
                )
            conn = self._writer.add_connection(topic, msgtype, typestore=self.typestore, **kw)
            self._conns[topic] = conn
        return conn

    def _write(self, topic: str, msgtype: str, msg, stamp: float) -> None:
        """``stamp``: the log's time [s] (offset already applied)."""
        self._writer.write(
            self._connection(topic, msgtype), int(round(stamp * 1e9)), self._serialize(msg, msgtype)
        )

    def write_mounts(self, stamp: float, mounts: dict[str, Mount]) -> None:
        """``/tf_static`` at ``stamp`` [s of the frames' clock]: ``base_link`` → each of ``mounts``."""
        t = stamp + self.clock_offset
        self._write("/tf_static", "tf2_msgs/msg/TFMessage", rosmsg.mounts_to_tf(self.typestore, t, mounts), t)
        self._mounts_written = True

    def _first_mounts(self, frame: SensorFrame) -> dict[str, Mount]:
        if self._mounts is not None:
            return self._mounts
        mounts = {cam.name: cam.extrinsics for cam in frame.cameras}
        for scan in (frame.lidar, frame.lrf):
            if scan is not None:
                mounts[scan.frame] = scan.mount
        if frame.imu is not None:
            mounts["imu"] = frame.imu.mount
        return mounts

    def write_frame(self, frame: SensorFrame) -> None:
        ts, off = self.typestore, self.clock_offset
        if not self._mounts_written:
            self.write_mounts(frame.stamp, self._first_mounts(frame))
        for cam in frame.cameras:
            t = cam.stamp + off
            self._write(
                f"/camera/{cam.name}/camera_info",
                "sensor_msgs/msg/CameraInfo",
                rosmsg.intrinsics_to_msg(ts, t, cam.name, cam.intrinsics),
                t,
            )
            self._write(
                f"/camera/{cam.name}/image_raw",
                "sensor_msgs/msg/Image",
                rosmsg.image_to_msg(ts, t, cam.name, cam.image),
                t,
            )
            if cam.depth is not None:
                self._write(
                    f"/camera/{cam.name}/depth",
                    "sensor_msgs/msg/Image",
                    rosmsg.image_to_msg(ts, t, cam.name, cam.depth),
                    t,
                )
        for topic, scan in (("/scan", frame.lidar), ("/lrf/scan", frame.lrf)):
            if scan is not None:
                scan = _shifted(scan, off)
                self._write(topic, "sensor_msgs/msg/LaserScan", rosmsg.scan_to_msg(ts, scan), scan.stamp)
        if frame.imu is not None:
            imu = _shifted(frame.imu, off)
            self._write("/imu/data", "sensor_msgs/msg/Imu", rosmsg.imu_to_msg(ts, imu), imu.stamp)
        if frame.gnss is not None:
            fix = _shifted(frame.gnss, off)
            self._write("/fix", "sensor_msgs/msg/NavSatFix", rosmsg.gnss_to_msg(ts, fix), fix.stamp)
        if frame.drive is not None or frame.steering is not None:
            t = (frame.drive or frame.steering).stamp + off
            self._write(
                "/joint_states",
                "sensor_msgs/msg/JointState",
                rosmsg.joints_to_msg(ts, t, frame.drive, frame.steering),
                t,
            )

    def close(self) -> Path:
        """Finish the log and move it to ``path`` (replacing what was there)."""
        self._writer.close()
        if self.path.is_dir() and not self.path.is_symlink():
            shutil.rmtree(self.path)
        elif self.path.exists():
            self.path.unlink()
        os.replace(self._tmp, self.path)
        shutil.rmtree(self._dir, ignore_errors=True)
        return self.path

    def discard(self) -> None:
        """Drop the unfinished log (nothing is left of it)."""
        with contextlib.suppress(Exception):  # thrown away whatever state it is in
            self._writer.close()
        shutil.rmtree(self._dir, ignore_errors=True)


def _shifted(reading, offset: float):
    """A HAL reading with its stamp moved by ``offset`` [s]."""
    return reading if not offset else dataclasses.replace(reading, stamp=reading.stamp + offset)
