"""The replay backend: recorded logs (rosbag1, rosbag2 sqlite3 or MCAP) as a :class:`robot.hal.Robot`.

Logs are read with ``rosbags`` (``AnyReader``: no ROS install). A topic map in the config says which
topic feeds which :class:`SensorFrame` field; mounts come from the config (or a ``/tf_static``
topic) because many logs carry no tf. ``sleep_until(t)`` advances the log cursor, so the stack runs
as fast as possible; with ``realtime = true`` it also waits for the wall clock. Commands sent to a
replay robot go nowhere (they are kept for inspection).

Errors are explicit: a missing log, a mapped topic that is not in the log, a topic whose type is not
supported, or a truncated file raise :class:`robot.config.ConfigError` naming what is wrong — except
optional topics (``optional = [...]``), which are dropped with a warning so the stack runs without them.
"""

from __future__ import annotations

import time
import warnings
from pathlib import Path

from pydantic import Field

from robot import rosmsg
from robot.config import ConfigError, MountConfig, Strict
from robot.hal import ActuatorCommand, CameraImage, SensorFrame


class ReplayTopics(Strict):
    """Topic names per role; leave a role empty when the log lacks it."""

    cameras: dict[str, str] = Field(
        default_factory=dict, description="camera name -> Image/CompressedImage topic"
    )
    camera_info: dict[str, str] = Field(default_factory=dict, description="camera name -> CameraInfo topic")
    depth: dict[str, str] = Field(default_factory=dict, description="camera name -> depth Image topic")
    lidar: str = ""
    lrf: str = ""
    imu: str = ""
    gnss: str = ""
    odom: str = ""
    joints: str = ""
    tf: str = ""


class ReplayConfig(Strict):
    log: Path | None = None
    topics: ReplayTopics = ReplayTopics()
    optional: tuple[str, ...] = Field((), description="topics that may be missing from the log")
    realtime: bool = False
    imu_mount: MountConfig = MountConfig()
    lidar_mount: MountConfig = MountConfig()
    lrf_mount: MountConfig = MountConfig()
    camera_mounts: dict[str, MountConfig] = Field(default_factory=dict)
    counts_per_rev: int = 16384
    gear_ratio: float = 22.0


class ReplayRobot:
    """Feeds the messages of a log as :class:`SensorFrame` s on the log's own clock."""

    def __init__(self, cfg: ReplayConfig, log: str | Path | None = None) -> None:
        from rosbags.highlevel import AnyReader, AnyReaderError

        path = Path(log or cfg.log or "")
        if not str(path) or not path.exists():
            raise ConfigError(f"replay log {path}: no such file or folder")
        self.cfg = cfg
        self.sent: list[ActuatorCommand] = []
        self.warnings: list[str] = []
        try:
            self._reader = AnyReader([path], default_typestore=rosmsg.typestore_for(path.suffix == ".bag"))
            self._reader.open()
        except (AnyReaderError, OSError, ValueError, KeyError) as err:
            raise ConfigError(f"replay log {path}: cannot be read ({type(err).__name__}: {err})") from None
        by_topic = {c.topic: c for c in self._reader.connections}
        self._roles: dict[str, tuple[str, str | None]] = {}  # topic -> (role, camera name)
        t = cfg.topics
        wanted = [
            ("lidar", t.lidar, None),
            ("lrf", t.lrf, None),
            ("imu", t.imu, None),
            ("gnss", t.gnss, None),
            ("odom", t.odom, None),
            ("joints", t.joints, None),
            ("tf", t.tf, None),
        ]
        wanted += [("camera", topic, name) for name, topic in t.cameras.items()]
        wanted += [("camera_info", topic, name) for name, topic in t.camera_info.items()]
        wanted += [("depth", topic, name) for name, topic in t.depth.items()]
        for role, topic, name in wanted:
            if not topic:
                continue
            if topic not in by_topic:
                if topic in cfg.optional:
                    self.warnings.append(
                        f"{path}: optional topic {topic} ({role}) not in log; running without it"
                    )
                    warnings.warn(self.warnings[-1], stacklevel=2)
                    continue
                have = ", ".join(sorted(by_topic)) or "none"
                raise ConfigError(f"replay log {path}: topic {topic} for {role} not found (log has: {have})")
            msgtype = by_topic[topic].msgtype
            if msgtype not in rosmsg.SUPPORTED_TYPES:
                raise ConfigError(f"replay log {path}: topic {topic} has unsupported type {msgtype}")
            self._roles[topic] = (role, name)
        if not self._roles:
            raise ConfigError(f"replay log {path}: the topic map selects no topic of this log")
        self._conns = [by_topic[tp] for tp in self._roles]
        self._iter = self._reader.messages(connections=self._conns)
        self._t0 = self._reader.start_time * 1e-9
        self._now = self._t0
        self._pending = None
        self._done = False
        self._intrinsics: dict[str, object] = {}
        self._mounts = {
            "imu": cfg.imu_mount.to_mount(),
            "lidar": cfg.lidar_mount.to_mount(),
            "lrf": cfg.lrf_mount.to_mount(),
            **{k: v.to_mount() for k, v in cfg.camera_mounts.items()},
        }
        self._wall0 = time.monotonic()
        self._buffer: dict = {}
        self.end_time = self._reader.end_time * 1e-9

    @property
    def finished(self) -> bool:
        return self._done and self._pending is None

    def clock(self) -> float:
        return self._now

    def send(self, cmd: ActuatorCommand) -> None:
        self.sent.append(cmd)

    def sleep_until(self, t: float) -> None:
        if self.cfg.realtime:
            delay = (t - self._t0) - (time.monotonic() - self._wall0)
            if delay > 0:
                time.sleep(delay)
        self._advance(t)
        self._now = max(self._now, t)

    def _next(self):
        if self._pending is None and not self._done:
            try:
                self._pending = next(self._iter)
            except StopIteration:
                self._done = True
            except Exception as err:  # truncated chunk, bad compression, ...
                self._done = True
                self.warnings.append(f"log ends early: {type(err).__name__}: {err}")
                warnings.warn(self.warnings[-1], stacklevel=2)
        return self._pending

    def _advance(self, t: float) -> None:
        while True:
            item = self._next()
            if item is None or item[1] * 1e-9 > t:
                return
            self._pending = None
            conn, _, raw = item
            try:
                msg = self._reader.deserialize(raw, conn.msgtype)
            except Exception as err:
                self.warnings.append(f"{conn.topic}: message could not be decoded ({err})")
                continue
            self._ingest(conn.topic, msg, item[1] * 1e-9)

    def _ingest(self, topic: str, msg, log_t: float) -> None:
        role, name = self._roles[topic]
        b = self._buffer
        if role == "imu":
            b["imu"] = rosmsg.imu_from_msg(msg, self._mounts["imu"])
        elif role == "gnss":
            fix = rosmsg.gnss_from_msg(msg)
            if fix is not None:
                b["gnss"] = fix
        elif role == "odom":
            b["odom"] = rosmsg.odom_from_msg(msg)
        elif role in ("lidar", "lrf"):
            b[role] = rosmsg.scan_from_msg(msg, role, self._mounts[role])
        elif role == "joints":
            d, s = rosmsg.joints_from_msg(msg, self.cfg.counts_per_rev, self.cfg.gear_ratio)
            if d is not None:
                b["drive"] = d
            if s is not None:
                b["steering"] = s
        elif role == "tf":
            for child, m in rosmsg.mounts_from_tf(msg).items():
                self._mounts.setdefault(child, m)
        elif role == "camera_info":
            self._intrinsics[name] = rosmsg.intrinsics_from_msg(msg)
        elif role == "depth":
            img, _ = rosmsg.image_from_msg(msg)
            b.setdefault("depth", {})[name] = img
        elif role == "camera":
            if msg.__msgtype__.endswith("CompressedImage"):
                rgb = rosmsg.compressed_from_msg(msg)
            else:
                rgb, kind = rosmsg.image_from_msg(msg)
                if kind != "rgb":
                    return
            # Intrinsics and mount are resolved in read(): CameraInfo / tf of the same instant may come later.
            b.setdefault("cameras", {})[name] = (rosmsg.stamp_of(msg), rgb)

    def read(self) -> SensorFrame:
        b, self._buffer = self._buffer, {}
        cams = b.pop("cameras", {})
        depth = b.pop("depth", {})
        images = []
        for name, (stamp, rgb) in sorted(cams.items()):
            intr = self._intrinsics.get(name)
            mount = self._mounts.get(name) or self._mounts.get(f"camera_{name}")
            if intr is None or mount is None:
                what = "CameraInfo" if intr is None else "mount (camera_mounts or tf)"
                self.warnings.append(f"camera {name}: image at {stamp:.3f} s without {what}; skipped")
                continue
            img = rosmsg.camera_image(name, stamp, rgb, intr, mount)
            images.append(
                CameraImage(img.stamp, name, img.image, img.intrinsics, img.extrinsics, depth.get(name))
            )
        return SensorFrame(stamp=self._now, cameras=tuple(images), **b)

    def close(self) -> None:
        self._reader.close()
