"""The replay backend: recorded logs (rosbag1, rosbag2 sqlite3 or MCAP) as a :class:`robot.hal.Robot`.

Logs are read with ``rosbags`` (``AnyReader``: no ROS install). A topic map in the config says which
topic feeds which :class:`SensorFrame` field. ``sleep_until(t)`` advances the log cursor to log time
``t``, so the stack runs as fast as possible; with ``realtime = true`` it also waits for the wall clock.
Commands sent to a replay robot go nowhere (they are kept for inspection).

Every message is used, in log order: ``read()`` hands out the messages the cursor has passed, at most
one per frame field (one IMU reading, one fix, one image per camera, ...); a message whose field is
already taken in this frame waits for the next ``read()``, and so does everything after it, so the order
across topics is kept and nothing is dropped. The log is finished when the cursor is at its end and
every message has been handed out. Readings keep their header stamps (the time of the measurement);
a header stamp more than ``stamp_tolerance`` from the message's log time (another clock, or none) is
replaced by the log time, with a warning.

Mounts: a sensor's mount is the config's when it gives one (``imu_mount``, ``camera_mounts``, ...),
else the log's ``/tf_static`` transform from ``base_link`` to the message's frame, else the identity
(with a warning). Odometry twists are in the child frame as REP-105 says, or in the odometry's own
frame with ``odom_twist_frame = "parent"`` (:func:`robot.rosmsg.odom_from_msg`).

Errors are explicit: a missing log, a mapped topic that is not in the log, a topic whose type is not
supported, or a truncated file raise :class:`robot.config.ConfigError` naming what is wrong — except
optional topics (``optional = [...]``), which are dropped with a warning so the stack runs without them.
A log that breaks off part way is replayed up to the break, with a warning.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from collections import Counter, deque
from pathlib import Path
from typing import Literal

from pydantic import Field

from robot import rosmsg
from robot.config import ConfigError, MountConfig, Strict
from robot.hal import ActuatorCommand, CameraImage, Mount, SensorFrame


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
    imu_mount: MountConfig | None = Field(None, description="none: the log's /tf_static, else identity")
    lidar_mount: MountConfig | None = Field(None, description="none: the log's /tf_static, else identity")
    lrf_mount: MountConfig | None = Field(None, description="none: the log's /tf_static, else identity")
    camera_mounts: dict[str, MountConfig] = Field(default_factory=dict)
    counts_per_rev: int = 16384
    gear_ratio: float = 22.0
    odom_twist_frame: Literal["child", "parent"] = Field(
        "child",
        description="frame of the odometry's twist: child (base_link, REP-105) or parent (the odometry's "
        "own world frame, as some drivers publish it)",
    )
    stamp_tolerance: float = Field(
        10.0, gt=0.0, description="[s] header stamps further than this from the log time are not used"
    )


# frame fields a message fills: one of each per read()
_FIELDS = {"imu": "imu", "gnss": "gnss", "odom": "odom", "lidar": "lidar", "lrf": "lrf"}


class ReplayRobot:
    """Feeds the messages of a log as :class:`SensorFrame` s on the log's own clock."""

    def __init__(self, cfg: ReplayConfig, log: str | Path | None = None) -> None:
        from rosbags.highlevel import AnyReader, AnyReaderError

        path = Path(log or cfg.log or "")
        if not str(path) or not path.exists():
            raise ConfigError(f"replay log {path}: no such file or folder")
        self.cfg = cfg
        self.path = path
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
                    self._warn(f"{path}: optional topic {topic} ({role}) not in log; running without it")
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
        self._config_mounts: dict[str, Mount] = {
            role: m.to_mount()
            for role, m in (("imu", cfg.imu_mount), ("lidar", cfg.lidar_mount), ("lrf", cfg.lrf_mount))
            if m is not None
        } | {k: v.to_mount() for k, v in cfg.camera_mounts.items()}
        self._tf: dict[str, Mount] = {}
        self.mount_sources: dict[str, str] = {}  # role or camera -> "config", "tf <frame>" or "identity"
        self._wall0 = time.monotonic()
        self._queue: deque[tuple[tuple[str, str | None], object, str]] = deque()  # (field, value, topic)
        self.counts: dict[str, Counter] = {tp: Counter() for tp in self._roles}
        self._roles_of_camera = {n: tp for tp, (role, n) in self._roles.items() if role == "camera"}
        self.end_time = self._reader.end_time * 1e-9

    def _warn(self, message: str) -> None:
        self.warnings.append(message)
        warnings.warn(message, stacklevel=3)

    @property
    def finished(self) -> bool:
        """The whole log has been read and handed out."""
        return self._done and self._pending is None and not self._queue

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
                self._warn(f"log ends early at {self._now - self._t0:.1f} s: {type(err).__name__}: {err}")
        return self._pending

    def _advance(self, t: float) -> None:
        while True:
            item = self._next()
            if item is None or item[1] * 1e-9 > t:
                return
            self._pending = None
            conn, log_ns, raw = item
            self.counts[conn.topic]["read"] += 1
            try:
                msg = self._reader.deserialize(raw, conn.msgtype)
                self._ingest(conn.topic, msg, log_ns * 1e-9)
            except Exception as err:
                self.counts[conn.topic]["undecodable"] += 1
                if self.counts[conn.topic]["undecodable"] == 1:
                    self._warn(f"{conn.topic}: message could not be decoded ({type(err).__name__}: {err})")

    def _stamped(self, topic: str, reading, log_t: float):
        """``reading`` with its header stamp, or the log time where the header's is not usable."""
        if abs(reading.stamp - log_t) <= self.cfg.stamp_tolerance:
            return reading
        c = self.counts[topic]
        c["restamped"] += 1
        if c["restamped"] == 1:
            self._warn(
                f"{topic}: header stamp {reading.stamp:.3f} s is {reading.stamp - log_t:+.1f} s off the log "
                "time; using the log time for this topic's messages that are off"
            )
        return dataclasses.replace(reading, stamp=log_t)

    def _mount(self, key: str, frame_id: str, camera: bool = False) -> Mount | None:
        """The mount of ``key`` (a role or a camera name) whose messages are in ``frame_id``; a sensor
        found nowhere is taken as aligned with ``base_link`` (a camera: None, its images are skipped)."""
        frame = frame_id.lstrip("/")
        if key in self._config_mounts:
            self.mount_sources[key] = "config"
            return self._config_mounts[key]
        for name in (frame, key, f"camera_{key}"):
            if name and name in self._tf:
                self.mount_sources[key] = f"tf {name}"
                return self._tf[name]
        if camera:
            return None
        if key not in self.mount_sources:
            self._warn(f"{key}: no mount in the config nor in the log's tf for frame {frame!r}; identity")
        self.mount_sources[key] = "identity"
        return Mount()

    def _queue_item(self, key: tuple[str, str | None], value, topic: str) -> None:
        self._queue.append((key, value, topic))

    def _ingest(self, topic: str, msg, log_t: float) -> None:
        role, name = self._roles[topic]
        frame_id = getattr(getattr(msg, "header", None), "frame_id", "")
        if role == "imu":
            reading = rosmsg.imu_from_msg(msg, self._mount("imu", frame_id))
            self._queue_item(("imu", None), self._stamped(topic, reading, log_t), topic)
        elif role == "gnss":
            fix = rosmsg.gnss_from_msg(msg)
            if fix is None:
                self.counts[topic]["no fix"] += 1
                return
            self._queue_item(("gnss", None), self._stamped(topic, fix, log_t), topic)
        elif role == "odom":
            odom = rosmsg.odom_from_msg(msg, self.cfg.odom_twist_frame)
            self._queue_item(("odom", None), self._stamped(topic, odom, log_t), topic)
        elif role in ("lidar", "lrf"):
            scan = rosmsg.scan_from_msg(msg, role, self._mount(role, frame_id))
            self._queue_item((role, None), self._stamped(topic, scan, log_t), topic)
        elif role == "joints":
            d, s = rosmsg.joints_from_msg(msg, self.cfg.counts_per_rev, self.cfg.gear_ratio)
            if d is not None or s is not None:
                self._queue_item(("joints", None), (d, s), topic)
        elif role == "tf":
            self._tf.update(rosmsg.mounts_from_tf(msg))
            self.counts[topic]["delivered"] += 1
        elif role == "camera_info":
            self._intrinsics[name] = rosmsg.intrinsics_from_msg(msg)
            self.counts[topic]["delivered"] += 1
        elif role == "depth":
            img, _ = rosmsg.image_from_msg(msg)
            self._queue_item(("depth", name), img, topic)
        elif role == "camera":
            if msg.__msgtype__.endswith("CompressedImage"):
                rgb = rosmsg.compressed_from_msg(msg)
            else:
                rgb, kind = rosmsg.image_from_msg(msg)
                if kind != "rgb":
                    self.counts[topic]["not rgb"] += 1
                    return
            # Intrinsics and mount are resolved in read(): CameraInfo / tf of the same instant may come later.
            self._queue_item(("camera", name), (rosmsg.stamp_of(msg), rgb, frame_id), topic)

    def read(self) -> SensorFrame:
        """The next messages in log order, at most one per frame field (see the module doc)."""
        b: dict = {}
        cams: dict[str, tuple] = {}
        depth: dict[str, object] = {}
        taken: set[tuple[str, str | None]] = set()
        while self._queue:
            key, value, topic = self._queue[0]
            fields = [("drive", None), ("steering", None)] if key[0] == "joints" else [key]
            if key[0] == "joints":
                fields = [f for f, v in zip(fields, value) if v is not None]
            if any(f in taken for f in fields):
                break
            self._queue.popleft()
            taken.update(fields)
            self.counts[topic]["delivered"] += 1
            if key[0] == "joints":
                d, s = value
                if d is not None:
                    b["drive"] = d
                if s is not None:
                    b["steering"] = s
            elif key[0] == "camera":
                cams[key[1]] = value
            elif key[0] == "depth":
                depth[key[1]] = value
            else:
                b[_FIELDS[key[0]]] = value
        images = []
        for name, (stamp, rgb, frame_id) in sorted(cams.items()):
            intr = self._intrinsics.get(name)
            mount = self._mount(name, frame_id, camera=True)
            if intr is None or mount is None:
                what = "CameraInfo" if intr is None else "mount (camera_mounts or tf)"
                self.counts[self._roles_of_camera[name]]["skipped"] += 1
                self.warnings.append(f"camera {name}: image at {stamp:.3f} s without {what}; skipped")
                continue
            img = rosmsg.camera_image(name, stamp, rgb, intr, mount)
            images.append(
                CameraImage(img.stamp, name, img.image, img.intrinsics, img.extrinsics, depth.get(name))
            )
        return SensorFrame(stamp=self._now, cameras=tuple(images), **b)

    def silent_topics(self) -> list[str]:
        """Mapped topics of which no message reached the stack (so far)."""
        return [tp for tp, c in self.counts.items() if not c["delivered"]]

    def summary(self) -> dict:
        """Per topic: messages read, handed to the stack, and why any were not; the mapped topics that
        gave nothing; mounts and warnings."""
        return {
            "log": str(self.path),
            "duration_s": self.end_time - self._t0,
            "topics": {tp: dict(c) for tp, c in self.counts.items()},
            "silent": self.silent_topics(),
            "mounts": dict(self.mount_sources),
            "warnings": list(self.warnings),
        }

    def close(self) -> None:
        self._reader.close()
