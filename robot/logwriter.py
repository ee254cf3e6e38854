"""Write :class:`robot.hal.SensorFrame` s to a ROS log (rosbag2 with MCAP or sqlite3 storage, or rosbag1),
so that a sim run replays through the replay backend exactly as a robot log would (``spr record``).

Topics written (the default :class:`robot.replay.ReplayTopics` for such logs is :func:`default_topics`):
``/camera/<name>/image_raw`` + ``/camera/<name>/camera_info`` (+ ``/camera/<name>/depth`` when
present), ``/scan`` (LiDAR), ``/lrf/scan``, ``/imu/data``, ``/fix``, ``/odom`` (twist), ``/joint_states``
(drive motor and steering encoders), ``/tf_static`` (sensor mounts, once).
Files are written to a temporary name and renamed on :meth:`LogWriter.close`.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from perception.geometry import Mount
from robot import rosmsg
from robot.hal import SensorFrame
from robot.replay import ReplayConfig, ReplayTopics


def default_topics(camera_names=("front",), depth_names=()) -> ReplayTopics:
    return ReplayTopics(
        cameras={n: f"/camera/{n}/image_raw" for n in camera_names},
        camera_info={n: f"/camera/{n}/camera_info" for n in camera_names},
        depth={n: f"/camera/{n}/depth" for n in depth_names},
        lidar="/scan",
        lrf="/lrf/scan",
        imu="/imu/data",
        gnss="/fix",
        odom="/odom",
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


class LogWriter:
    """``fmt``: 'mcap' (rosbag2 + MCAP, default), 'sqlite3' (rosbag2) or 'rosbag1' (``.bag``)."""

    def __init__(self, path: str | Path, fmt: str = "mcap") -> None:
        self.path = Path(path)
        self.fmt = fmt
        self._tmp = self.path.with_name(self.path.name + ".part")
        if self._tmp.exists():
            shutil.rmtree(self._tmp) if self._tmp.is_dir() else self._tmp.unlink()
        if fmt == "rosbag1":
            from rosbags.rosbag1 import Writer

            self.typestore = rosmsg.typestore_for(ros1=True)
            self._writer = Writer(self._tmp)
            self._serialize = self.typestore.serialize_ros1
        elif fmt in ("mcap", "sqlite3"):
            from rosbags.rosbag2 import StoragePlugin, Writer

            self.typestore = rosmsg.typestore_for(ros1=False)
            plugin = StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3
            self._writer = Writer(self._tmp, version=9, storage_plugin=plugin)
            self._serialize = self.typestore.serialize_cdr
        else:
            raise ValueError(f"unknown log format {fmt!r} (mcap, sqlite3, rosbag1)")
        self._writer.open()
        self._conns: dict[str, object] = {}
        self._mounts_written = False

    def _write(self, topic: str, msgtype: str, msg, stamp: float) -> None:
        conn = self._conns.get(topic)
        if conn is None:
            conn = self._conns[topic] = self._writer.add_connection(topic, msgtype, typestore=self.typestore)
        self._writer.write(conn, int(round(stamp * 1e9)), self._serialize(msg, msgtype))

    def write_mounts(self, stamp: float, mounts: dict[str, Mount]) -> None:
        self._write(
            "/tf_static", "tf2_msgs/msg/TFMessage", rosmsg.mounts_to_tf(self.typestore, stamp, mounts), stamp
        )
        self._mounts_written = True

    def write_frame(self, frame: SensorFrame) -> None:
        ts = self.typestore
        for cam in frame.cameras:
            if not self._mounts_written:
                self.write_mounts(cam.stamp, {cam.name: cam.extrinsics})
            self._write(
                f"/camera/{cam.name}/camera_info",
                "sensor_msgs/msg/CameraInfo",
                rosmsg.intrinsics_to_msg(ts, cam.stamp, cam.name, cam.intrinsics),
                cam.stamp,
            )
            self._write(
                f"/camera/{cam.name}/image_raw",
                "sensor_msgs/msg/Image",
                rosmsg.image_to_msg(ts, cam.stamp, cam.name, cam.image),
                cam.stamp,
            )
            if cam.depth is not None:
                self._write(
                    f"/camera/{cam.name}/depth",
                    "sensor_msgs/msg/Image",
                    rosmsg.image_to_msg(ts, cam.stamp, cam.name, cam.depth),
                    cam.stamp,
                )
        if frame.lidar is not None:
            self._write(
                "/scan", "sensor_msgs/msg/LaserScan", rosmsg.scan_to_msg(ts, frame.lidar), frame.lidar.stamp
            )
        if frame.lrf is not None:
            self._write(
                "/lrf/scan", "sensor_msgs/msg/LaserScan", rosmsg.scan_to_msg(ts, frame.lrf), frame.lrf.stamp
            )
        if frame.imu is not None:
            self._write("/imu/data", "sensor_msgs/msg/Imu", rosmsg.imu_to_msg(ts, frame.imu), frame.imu.stamp)
        if frame.gnss is not None:
            self._write(
                "/fix", "sensor_msgs/msg/NavSatFix", rosmsg.gnss_to_msg(ts, frame.gnss), frame.gnss.stamp
            )
        if frame.drive is not None or frame.steering is not None:
            t = (frame.drive or frame.steering).stamp
            self._write(
                "/joint_states",
                "sensor_msgs/msg/JointState",
                rosmsg.joints_to_msg(ts, t, frame.drive, frame.steering),
                t,
            )

    def close(self) -> Path:
        self._writer.close()
        if self.path.exists():
            shutil.rmtree(self.path) if self.path.is_dir() else self.path.unlink()
        self._tmp.replace(self.path)
        return self.path
