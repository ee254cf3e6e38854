"""The stack: HAL → perception → mapping → control, one object, the same on every backend (DESIGN.md §2).

``Stack.step(frame)`` is called once per control tick with what the HAL delivered and returns the
:class:`ActuatorCommand` to send. It reads like the system description:

1. state estimation: the EKF predicts on wheel speed, steering angle and IMU yaw rate (or an odometry
   twist) and fuses gated GNSS fixes; 2D LiDAR SLAM refines the pose when scans arrive;
2. perception, at its own rate, on the configured cameras: segmentation → depth check → IPM → filter →
   PPHT → clustering, and vehicle footprints (monocular or RGB-D);
3. mapping: segments into the incremental line map at the estimated pose, footprints into the
   vehicle tracks; spots re-detected from the map every ``spot_period`` seconds while a recorder shows
   them (``mapping.live_spots`` for always), and in every ``snapshot()``;
4. control: the patrol driver follows the route on the *estimated* pose; the safety layer filters the
   set-points (watchdog, e-stop, speed limit, LiDAR obstacle stop); the low-level loops turn them into
   efforts.

Ground truth never enters here. Visualisation goes to the ``recorder`` sink (a ``NullRecorder`` by
default).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field

from mapping import geojson
from mapping.ekf import DeadReckoningEKF, EkfConfig, yaw_rate_in_base
from mapping.geo import LocalProjection
from mapping.line_map import LineMap, LineMapConfig, bridge_hidden_gaps, drop_under_vehicles, snap_ends
from mapping.spots import Spot, SpotConfig, detect_spots
from perception.camera import BevSpec
from perception.geometry import Pose2
from perception.mask_filter import MaskFilterConfig
from perception.pipeline import PerceptionConfig, Pipeline
from perception.types import Footprint, LineSegment
from robot.config import ConfigError, RobotConfig, Strict
from robot.hal import ActuatorCommand, FaultLog, SensorFrame
from robot.lowlevel import LowLevelController
from robot.patrol import PatrolConfig, PatrolDriver
from robot.recorder import NullRecorder
from robot.safety import SafetyLayer, SafetyParams, speed_from_drive

DEFAULT_MODEL = Path(__file__).resolve().parents[1] / "assets" / "models" / "seg.onnx"


class PerceptionSettings(Strict):
    segmenter: Literal["classical", "cnn"] = "cnn"
    bev_near: float = Field(0.5, ge=0.0, description="[m] BEV region starts this far ahead of each camera")
    bev_far: float = Field(8.0, gt=1.0, le=30.0, description="[m] far-field crop: BEV and mask filter range")
    bev_half_width: float = Field(5.0, gt=0.5, le=20.0, description="[m] BEV half width across each camera")
    model: str = Field("", description="ONNX segmenter path; empty = the shipped assets/models/seg.onnx")
    threads: int = Field(1, ge=1, le=64, description="onnxruntime intra-op threads")
    rate_hz: float = Field(10.0, gt=0.0, le=100.0, description="camera frames processed per second (at most)")
    cameras: tuple[str, ...] = Field(
        ("left", "right"), description="cameras whose images feed lines and vehicles"
    )
    vehicles: Literal["camera", "rgbd", "none"] = Field(
        "rgbd",
        description="vehicle footprints from the depth images (rgbd) or the segmentation mask (camera)",
    )
    ground_check: bool = Field(
        True,
        description="drop marking pixels that a camera's depth image puts above the ground (cars, kerbs)",
    )


class LocalisationSettings(Strict):
    slam: bool = Field(
        True, description="2D LiDAR SLAM gives the pose (the EKF seeds it and covers degenerate scans)"
    )
    gnss: bool = Field(True, description="fuse GNSS fixes in the EKF (used when SLAM is off)")


# ``--occupancy-source`` of `spr run` / `spr patrol` → (stack.perception.vehicles, stack.mapping.occupancy)
OCCUPANCY_SOURCES = {
    "camera": ("camera", "footprints"),
    "rgbd": ("rgbd", "footprints"),
    "lrf": ("none", "lrf"),
    "fused": ("rgbd", "fused"),
}


class MappingSettings(Strict):
    spot_period: float = Field(2.0, gt=0.0, description="[s] re-detect spots from the map this often")
    live_spots: bool = Field(
        False,
        description="re-detect spots every spot_period even when no recorder shows them "
        "(they are always detected when a snapshot is taken)",
    )
    min_support: int = Field(2, ge=1, description="map segments seen fewer times are not used for spots")
    occupancy_overlap: float = Field(
        0.2, gt=0.0, lt=1.0, description="vehicle/spot overlap fraction for occupied"
    )
    vehicle_aware_lines: bool = Field(
        True,
        description="read the marking map out with the mapped vehicles: drop 'lines' lying under a car "
        "(mapping.line_map.drop_under_vehicles), join pieces of a line that cars hide in between (bridge_hidden_gaps)",
    )
    occupancy: Literal["footprints", "lrf", "fused"] = Field(
        "fused",
        description="spot occupancy from vehicle footprints, the vertical LRF's object points, or both; "
        "lrf is the laser inspection mode: markings and spots too come from the LRF alone (its paint returns)",
    )
    vehicle_eps: float = Field(0.5, gt=0.0, description="[m] DBSCAN neighbourhood of footprint centres")
    vehicle_min_detections: int = Field(3, ge=1, description="footprints that make a vehicle")
    vehicle_min_confidence: float = Field(0.5, ge=0.0, le=1.0, description="weaker footprints are ignored")
    vehicle_fragment_overlap: float = Field(
        0.5,
        gt=0.0,
        le=1.0,
        description="a vehicle box this much inside a larger, better-seen one is a fragment "
        "of that car and is dropped (mapping.occupancy.drop_fragments; 1 keeps every box)",
    )


class StackConfig(Strict):
    perception: PerceptionSettings = PerceptionSettings()
    localisation: LocalisationSettings = LocalisationSettings()
    mapping: MappingSettings = MappingSettings()
    patrol: PatrolConfig = PatrolConfig()
    follow_rate_hz: float = Field(
        50.0, gt=0.0, le=1000.0, description="path follower rate (loops run every tick)"
    )
    safety: SafetyParams = SafetyParams()


def perception_config_for(mount, p: PerceptionSettings) -> PerceptionConfig:
    """Pipeline config of one camera: the BEV box from ``bev_near`` to ``bev_far`` ahead of the camera's
    ground point and ``bev_half_width`` across, as the axis-aligned ``base_link`` box around it."""
    c, s = math.cos(mount.yaw), math.sin(mount.yaw)
    local = np.array(
        [
            [p.bev_near, -p.bev_half_width],
            [p.bev_near, p.bev_half_width],
            [p.bev_far, -p.bev_half_width],
            [p.bev_far, p.bev_half_width],
        ]
    )
    xy = np.array([mount.x, mount.y]) + local @ np.array([[c, s], [-s, c]])
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    spec = BevSpec(float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]), 0.02)
    lateral = float(np.abs(xy[:, 1]).max())
    return PerceptionConfig(
        bev=spec,
        mask_filter=MaskFilterConfig(max_range=p.bev_far, max_lateral=lateral),
        **({} if p.ground_check else {"ground_rel": None}),
    )


def make_segmenter(p: PerceptionSettings):
    if p.segmenter == "classical":
        from perception.segmentation import ClassicalSegmenter

        return ClassicalSegmenter()
    from perception.cnn import OnnxSegmenter

    try:
        return OnnxSegmenter(p.model or DEFAULT_MODEL, threads=p.threads)
    except ValueError as err:  # a missing, corrupt or wrong-shaped model file is a configuration error
        raise ConfigError(f"stack.perception.model: {err}") from None


@dataclass
class StackTiming:
    """Wall time [s] spent per component, summed over the run."""

    seconds: dict[str, float] = field(default_factory=dict)

    def add(self, name: str, dt: float) -> None:
        self.seconds[name] = self.seconds.get(name, 0.0) + dt


@dataclass(frozen=True)
class StackSnapshot:
    """What the stack knows: map segments and spots in ``map``, vehicles, occupancy, its path."""

    segments: tuple[LineSegment, ...]
    spots: tuple[Spot, ...]
    occupied: tuple[bool, ...]
    occupancy_confidence: tuple[float, ...]
    vehicles: tuple[Footprint, ...]
    path: np.ndarray  # (N, 4): t, x, y, yaw of the estimated base_link pose
    faults: tuple[tuple[float, str, str], ...]
    # (N, 4) the EKF's own pose at the same ticks: dead reckoning when SLAM runs (the EKF then fuses no
    # GNSS), the GNSS-fused estimate otherwise; ``path`` is the same without SLAM
    ekf_path: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    slam: bool = False


class Stack:
    def __init__(
        self,
        robot_cfg: RobotConfig,
        cfg: StackConfig,
        route: np.ndarray,
        origin: tuple[float, float],
        start_pose: Pose2,
        recorder=None,
    ) -> None:
        self.robot_cfg, self.cfg = robot_cfg, cfg
        g = robot_cfg.geometry
        self.rec = recorder or NullRecorder()
        self.faults = FaultLog()
        self.timing = StackTiming()
        self.projection = LocalProjection(*origin)
        # 1. state estimation
        gm = robot_cfg.sensors.gnss.mount
        self.ekf = DeadReckoningEKF(EkfConfig(wheelbase=g.wheelbase, gnss_lever_arm=(gm.x, gm.y)), start_pose)
        self.slam = None
        if cfg.localisation.slam and robot_cfg.sensors.lidar.enabled:
            from mapping.slam import LidarSlam, SlamConfig

            self.slam = LidarSlam(SlamConfig(), initial_pose=start_pose)
        self._slam_pose: Pose2 | None = None
        self._slam_odom = start_pose
        # 2. perception: one segmenter, one pipeline per camera (its BEV region follows the mount)
        segmenter = make_segmenter(cfg.perception)
        mounts = {c.name: c.mount.to_mount() for c in robot_cfg.sensors.cameras if c.enabled}
        missing = [n for n in cfg.perception.cameras if n not in mounts]
        if missing:
            raise ConfigError(
                f"stack.perception.cameras: {missing} not among the robot's enabled cameras {sorted(mounts)}"
            )
        self.pipelines = {
            n: Pipeline(
                perception_config_for(mounts[n], cfg.perception),
                segmenter,
                vehicle_detector=self._vehicle_detector(),
            )
            for n in cfg.perception.cameras
        }
        self._perception_period = 1.0 / cfg.perception.rate_hz
        self._last_perception = -math.inf
        # 3. mapping
        self.line_map = LineMap(LineMapConfig())
        self.spot_config = SpotConfig()
        self.tracks = self._vehicle_tracks()
        self.spots: list[Spot] = []
        self.inspector = None
        if cfg.mapping.occupancy in ("lrf", "fused"):
            if not robot_cfg.sensors.lrf.enabled:
                raise ConfigError(
                    f"stack.mapping.occupancy = {cfg.mapping.occupancy!r} needs robot.sensors.lrf.enabled"
                )
            from mapping.laser_inspection import LrfInspector

            self.inspector = LrfInspector()
        self._last_spots = -math.inf
        # 4. control
        self.patrol = PatrolDriver(route, cfg.patrol, g.wheelbase, g.max_steer)
        self.safety = SafetyLayer(robot_cfg, cfg.safety, self.faults)
        self.lowlevel = LowLevelController(robot_cfg)
        self._follow_period = 1.0 / cfg.follow_rate_hz
        self._last_follow = -math.inf
        self._last_t: float | None = None
        self._wheel_speed: float | None = None
        self._steer: float | None = None
        self._path: list[tuple[float, float, float, float]] = []
        self._ekf_path: list[tuple[float, float, float, float]] = []
        self.perception_frames = 0

    # ----------------------------------------------------------------------------- components
    def _vehicle_detector(self):
        src = self.cfg.perception.vehicles
        if src == "none":
            return None
        return _RgbdVehicles() if src == "rgbd" else _MonoVehicles()

    def _vehicle_tracks(self):
        from mapping.occupancy import OccupancyConfig, VehicleTracker

        m = self.cfg.mapping
        return VehicleTracker(
            OccupancyConfig(
                eps=m.vehicle_eps,
                min_samples=m.vehicle_min_detections,
                overlap_threshold=m.occupancy_overlap,
                min_confidence=m.vehicle_min_confidence,
                fragment_overlap=m.vehicle_fragment_overlap,
            )
        )

    @property
    def pose(self) -> Pose2:
        """The pose mapping and driving use: SLAM's when it has one, else the EKF's."""
        odom = self.ekf.pose()
        if self._slam_pose is None:
            return odom
        # SLAM's pose at the last scan, carried forward by the odometry since then
        return self._slam_pose.compose(self._slam_odom.inverse().compose(odom))

    # ----------------------------------------------------------------------------- the tick
    def step(self, frame: SensorFrame) -> ActuatorCommand:
        now = frame.stamp
        self.rec.set_time(now)
        t0 = time.perf_counter()
        self._estimate(frame, now)  # 1. state estimation
        t1 = time.perf_counter()
        self.timing.add("estimation", t1 - t0)
        if frame.lidar is not None and self.slam is not None:
            from mapping.slam import scan_points_of

            self._slam_odom = self.ekf.pose()
            self._slam_pose = self.slam.update(
                scan_points_of(frame.lidar), self._slam_odom, now
            ).pose  # 1b. SLAM
            t2 = time.perf_counter()
            self.timing.add("slam", t2 - t1)
            t1 = t2
        pose = self.pose
        if frame.lrf is not None and self.inspector is not None:
            t2 = time.perf_counter()
            self.inspector.add(frame.lrf, pose)  # 1c. laser inspection points into map
            self.timing.add("lrf", time.perf_counter() - t2)
        if (
            frame.cameras
            and not self.laser_only
            and now - self._last_perception >= self._perception_period - 1e-9
        ):
            self._perceive(frame, pose)  # 2.+3. perception and mapping
            self._last_perception = now
        t2 = time.perf_counter()
        live = getattr(self.rec, "active", True) or self.cfg.mapping.live_spots
        if live and now - self._last_spots >= self.cfg.mapping.spot_period:
            self.update_spots()  # 3b. spots from the map (for whoever watches; snapshot() detects anyway)
            self._last_spots = now
        t3 = time.perf_counter()
        self.timing.add("spots", t3 - t2)
        cmd = self._control(frame, pose, now)  # 4. control
        self.timing.add("control", time.perf_counter() - t3)
        self._path.append((now, pose.x, pose.y, pose.yaw))
        odom = self.ekf.pose()
        self._ekf_path.append((now, odom.x, odom.y, odom.yaw))
        self.rec.log_pose("estimated", pose)
        return cmd

    def _estimate(self, frame: SensorFrame, now: float) -> None:
        if frame.drive is None and frame.imu is None and frame.odom is None and frame.gnss is None:
            return  # nothing new: predict at the next reading over the whole interval
        dt = 0.0 if self._last_t is None else now - self._last_t
        self._last_t = now
        g = self.robot_cfg.geometry
        if frame.drive is not None:
            self._wheel_speed = speed_from_drive(frame.drive, g.tire_radius)
        if frame.steering is not None:
            self._steer = frame.steering.angle
        yaw_rate = None if frame.imu is None else yaw_rate_in_base(frame.imu.gyro, frame.imu.mount)
        if frame.odom is not None and frame.steering is None:
            self.ekf.step_twist(dt, frame.odom.v, frame.odom.yaw_rate, yaw_rate)
        else:
            self.ekf.step(dt, self._wheel_speed if frame.drive is not None else None, self._steer, yaw_rate)
        # With SLAM the EKF is pure dead reckoning: it seeds scan registration with relative motion, and
        # GNSS jumps (0.5 m noise) would only be motion SLAM has to undo. Without SLAM, GNSS is fused.
        if (
            frame.gnss is not None
            and self.cfg.localisation.gnss
            and self.slam is None
            and frame.gnss.quality > 0
        ):
            xy = self.projection.to_local([[frame.gnss.lon, frame.gnss.lat]])[0]
            self.ekf.update_gnss(xy, frame.gnss.std_m)

    def _perceive(self, frame: SensorFrame, pose: Pose2) -> None:
        for name in self.cfg.perception.cameras:
            cam = frame.camera(name)
            if cam is None:
                continue
            t0 = time.perf_counter()
            pipeline = self.pipelines[name]
            res = pipeline.step(cam.image, cam.intrinsics, cam.extrinsics, cam.depth)
            t1 = time.perf_counter()
            for k, v in res.timing.items():
                if k != "total":
                    self.timing.add(f"perception.{k}", v)
            self.line_map.update(res.lines, pose)
            self.tracks.add(res.footprints, pose)
            self.timing.add("mapping", time.perf_counter() - t1)
            self.perception_frames += 1
            self.rec.log_camera(name, cam.image, res.mask)
            self.rec.log_bev(res.bev, _segments_px(res.lines, pipeline.config.bev))
            self.timing.add("perception", t1 - t0)

    @property
    def laser_only(self) -> bool:
        """The laser inspection mode: markings, spots and occupancy from the vertical LRF alone (camera
        frames, if any arrive, are not processed)."""
        return self.cfg.mapping.occupancy == "lrf" and self.inspector is not None

    def vehicles(self) -> list:
        """The vehicle map: the fused footprint tracks less what the LiDAR (SLAM) map shows to be static
        structure (walls, fences, buildings' faces: ``mapping.occupancy.drop_structure``)."""
        from mapping.occupancy import drop_structure

        cars = self.tracks.vehicles()
        if self.slam is None or not cars:
            return cars
        key = len(self.slam.keyframes)
        if getattr(self, "_structure_key", None) != key:
            self._structure_key, self._structure_pts = key, self.slam.map_points()
        return drop_structure(cars, self._structure_pts)

    def map_segments(self) -> list[LineSegment]:
        """The marking map in ``map``: the camera line map (read out with the mapped vehicles unless
        ``mapping.vehicle_aware_lines`` is off: no lines under a car, pieces a car hides joined, ends at
        the line they run into), or the LRF's guideline map in laser-only mode."""
        if self.laser_only:
            return self.inspector.marking_segments()
        segs = self.line_map.segments(min_support=self.cfg.mapping.min_support)
        if not self.cfg.mapping.vehicle_aware_lines:
            return segs
        cars = [v.corners() for v in self.vehicles()]
        return snap_ends(bridge_hidden_gaps(drop_under_vehicles(segs, cars), cars))

    def update_spots(self) -> list[LineSegment]:
        """Re-detect the spots from the marking map; returns the map segments they were detected on."""
        segs = self.map_segments()
        self.spots = detect_spots(segs, self.spot_config)
        if getattr(self.rec, "active", True):
            self.rec.log_map(
                [np.array([s.p0, s.p1]) for s in segs],
                [(s.polygon, o) for s, o in zip(self.spots, self.occupancy()[0])],
                [v.corners() for v in self.vehicles()],
            )
        return segs

    def occupancy(self) -> tuple[list[bool], list[float]]:
        """Per detected spot (occupied, confidence) from the configured source."""
        from mapping.occupancy import occupancy

        source = self.cfg.mapping.occupancy
        res = occupancy(self.spots, self.vehicles(), self.cfg.mapping.occupancy_overlap)
        if self.inspector is not None and self.spots:
            from mapping.laser_inspection import fuse, laser_only

            laser = self.inspector.occupancy(
                [s.polygon for s in self.spots], [s.entrance for s in self.spots]
            )
            res = laser_only(laser) if source == "lrf" else fuse(res, laser)
        return [r[0] for r in res], [r[1] for r in res]

    def _control(self, frame: SensorFrame, pose: Pose2, now: float) -> ActuatorCommand:
        if now - self._last_follow >= self._follow_period - 1e-9:  # path follower at its own rate
            sp = self.patrol.update(pose, self._wheel_speed or 0.0)
            self.safety.setpoint(sp.speed, sp.steer, now)
            self._last_follow = now
        ahead = self.patrol.path_ahead(pose) if frame.lidar is not None else None
        safe = self.safety.update(frame, now, ahead)
        cmd = self.lowlevel.update(frame, safe.speed, safe.steer, now)
        return self.safety.filter(cmd)

    # ----------------------------------------------------------------------------- results
    @property
    def done(self) -> bool:
        return self.patrol.done

    def snapshot(self) -> StackSnapshot:
        segs = self.update_spots()
        occ, conf = self.occupancy()
        return StackSnapshot(
            segments=tuple(segs),
            spots=tuple(self.spots),
            occupied=tuple(occ),
            occupancy_confidence=tuple(conf),
            vehicles=tuple(self.vehicles()),
            path=np.asarray(self._path, dtype=float).reshape(-1, 4),
            faults=tuple(self.faults.entries),
            ekf_path=np.asarray(self._ekf_path, dtype=float).reshape(-1, 4),
            slam=self.slam is not None,
        )


def map_collection(snap: StackSnapshot, proj: LocalProjection) -> dict:
    """``map.geojson``: markings, spots (type, occupied, confidence), vehicles, the robot's path."""
    feats = []
    for i, s in enumerate(snap.segments):
        feats.append(
            geojson.marking_feature(f"m{i}", s.p0, s.p1, s.width, s.color, proj, support=int(s.support))
        )
    for i, (sp, occ, conf) in enumerate(zip(snap.spots, snap.occupied, snap.occupancy_confidence)):
        feats.append(
            geojson.spot_feature(
                f"s{i}",
                sp.polygon,
                sp.type,
                occ,
                proj,
                entrance=sp.entrance,
                confidence=float(min(sp.confidence, conf) if occ else sp.confidence),
            )
        )
    for i, v in enumerate(snap.vehicles):
        feats.append(geojson.vehicle_feature(f"v{i}", v.corners(), proj, detections=int(v.detections)))
    if len(snap.path) >= 2:
        step = max(1, len(snap.path) // 2000)
        feats.append(geojson.path_feature("path", snap.path[::step, 1:3], proj))
    return geojson.feature_collection(feats, proj)


def _segments_px(lines, spec) -> list[np.ndarray]:
    """Segments in base_link -> BEV pixel (col, row) polylines for the recorder."""
    return [spec.base_to_bev(np.array([s.p0, s.p1]))[:, ::-1] for s in lines]


class _MonoVehicles:
    """Footprints from the segmentation mask's vehicle pixels (ground contact + IPM)."""

    def detect(self, mask, intrinsics, mount, depth=None):
        from perception.vehicles import detect_vehicles_mono

        return detect_vehicles_mono(mask, intrinsics, mount)


class _RgbdVehicles:
    """Footprints from the aligned depth image (ground removal, clustering, L-shape box fit); every
    ``every``-th frame of a camera, depth subsampled by 4 and cut at 9 m (D455 noise grows with range)."""

    def __init__(self, every: int = 2) -> None:
        from perception.vehicles import VehicleParams

        self.params = VehicleParams(stride=4, max_range=9.0)
        self.every = every
        self._n = 0

    def detect(self, mask, intrinsics, mount, depth=None):
        from perception.vehicles import detect_vehicles_rgbd

        self._n += 1
        if depth is None or self._n % self.every:
            return []
        return detect_vehicles_rgbd(depth, intrinsics, mount, self.params)
