"""The stack: HAL → perception → mapping → control, one object, the same on every backend.

``Stack.step(frame)`` is called once per control tick with what the HAL delivered and returns the
:class:`ActuatorCommand` to send. It reads like the system description:

1. state estimation: the EKF predicts on wheel speed, steering angle and IMU yaw rate (or an odometry
   twist) and fuses gated GNSS fixes; 2D LiDAR SLAM refines the pose when scans arrive; the vertical
   LRF's returns go into the inspection grid at that pose;
2. perception, at its own rate, on the configured cameras: segmentation → depth check → IPM → filter →
   PPHT → clustering, and vehicle footprints (monocular or RGB-D);
3. mapping: segments into the incremental line map at the estimated pose, footprints into the
   vehicle tracks; spots re-detected from the map when a recorder wants the map layers (at its own
   rate), every ``spot_period`` seconds with ``mapping.live_spots``, and in every ``snapshot()``;
4. control: the patrol driver follows the route on the *estimated* pose; the safety layer filters the
   set-points (watchdog, e-stop, speed limit, LiDAR obstacle stop); the low-level loops turn them into
   efforts.

With ``perception.workers = 2`` (pipelined) steps 2 and 3 of a frame are split: its pipelines run in a
worker thread while the loop goes on, and their results are mapped exactly one perception period later,
at the pose of the frame's time (:meth:`Stack.close` maps the last one and joins the worker).

Before all of it the safety layer screens the frame: unusable readings (non-finite, blind, frozen) are
dropped and the sensors the stack relies on are watched (:func:`requirements`); a lost sensor brings a
stop or the degraded mode. A stage that raises (perception, mapping, SLAM, the LRF inspection) does not
stop the stack: the frame is skipped, the failure logged, and the robot runs degraded until the stage
works again.

:class:`StackConfig` (``[stack]`` of a scenario or of ``robot.toml``) holds the libraries' own configs
(``perception.pipeline``, ``mapping.spots``, ``localisation.ekf``, ...); the few fields of theirs that
follow from the robot or from each camera's mount are set here and cannot be given.

Ground truth never enters here. Visualisation goes to the ``recorder`` sink (a ``NullRecorder`` by
default).
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from mapping import geojson
from mapping.ekf import DeadReckoningEKF, EkfConfig, SensorFusion, yaw_in_base, yaw_rate_in_base
from mapping.geo import LocalProjection
from mapping.laser_inspection import InspectionConfig, LrfInspector, fuse, laser_only
from mapping.line_map import (
    BridgeConfig,
    CoveredConfig,
    JunctionConfig,
    LineMap,
    LineMapConfig,
    PairBlurConfig,
    UnderVehicleConfig,
    bridge_hidden_gaps,
    drop_covered,
    drop_pair_blurs,
    drop_under_vehicles,
    extend_hidden_ends,
    snap_ends,
    trim_overshoots,
)
from mapping.occupancy import OccupancyConfig, StructureConfig, VehicleTracker, drop_structure, occupancy
from mapping.slam import LidarSlam, SlamConfig, scan_points_of
from mapping.spots import Spot, SpotConfig, detect_spots
from perception.camera import BevSpec
from perception.geometry import Pose2
from perception.pipeline import Pipeline, PipelineConfig
from perception.segmentation import ClassicalSegmenter, ClassicalSegmenterConfig
from perception.types import Footprint, LineSegment
from perception.vehicles import VehicleConfig, detect_vehicles_mono, detect_vehicles_rgbd
from robot.config import ConfigError, RobotConfig, Strict, set_elsewhere
from robot.hal import ActuatorCommand, FaultLog, SensorFrame
from robot.health import Requirement, frozen_count
from robot.kinematics import speed_from_rpm
from robot.lowlevel import LowLevelController
from robot.patrol import PatrolConfig, PatrolDriver, PatrolSetpoints
from robot.recorder import NullRecorder
from robot.safety import SafetyConfig, SafetyLayer

DEFAULT_MODEL = Path(__file__).resolve().parents[1] / "assets" / "models" / "seg.onnx"

# The pipeline's fields that follow from each camera's mount and the BEV box below (pipeline_config_for)
_PER_CAMERA = {
    "bev": "stack.perception.bev_near, bev_far, bev_half_width and bev_resolution (per camera)",
    "mask_filter.max_range": "stack.perception.bev_far",
    "mask_filter.max_lateral": "the camera's mount and the BEV box (stack.perception.bev_*)",
    "mask_filter.origin_xy": "the camera's mount",
    "clustering.pixel_size": "stack.perception.bev_resolution",
}


class PerceptionConfig(Strict):
    """``[stack.perception]``: which cameras, which segmenter, the BEV box, and the libraries' configs."""

    segmenter: Literal["classical", "cnn"] = "cnn"
    bev_near: float = Field(0.5, ge=0.0, description="[m] BEV region starts this far ahead of each camera")
    bev_far: float = Field(8.0, gt=1.0, le=30.0, description="[m] far-field crop: BEV and mask filter range")
    bev_half_width: float = Field(5.0, gt=0.5, le=20.0, description="[m] BEV half width across each camera")
    bev_resolution: float = Field(0.02, gt=0.0, le=0.2, description="[m/px] BEV cell size")
    model: str = Field("", description="ONNX segmenter path; empty = the shipped assets/models/seg.onnx")
    threads: int = Field(1, ge=1, le=64, description="onnxruntime intra-op threads")
    workers: Literal[1, 2] = Field(
        1,
        description="1: perception runs in the control loop; 2 (pipelined): each frame's perception runs "
        "in a worker thread while the loop goes on, and its result is mapped one perception period "
        "later with the pose of the frame's time (deterministic, the same final map; a second core)",
    )
    rate_hz: float = Field(10.0, gt=0.0, le=100.0, description="camera frames processed per second (at most)")
    cameras: tuple[str, ...] = Field(
        ("left", "right"), description="cameras whose images feed lines and vehicles"
    )
    vehicle_source: Literal["camera", "rgbd", "none"] = Field(
        "rgbd",
        description="vehicle footprints from the depth images (rgbd) or the segmentation mask (camera)",
    )
    rgbd_every: int = Field(
        2, ge=1, description="the RGB-D vehicle detector runs on every n-th frame of a camera"
    )
    ground_check: bool = Field(
        True,
        description="drop marking pixels that a camera's depth image puts above the ground (cars, kerbs); "
        "pipeline.ground_rel and ground_abs are its thresholds",
    )
    classical: ClassicalSegmenterConfig = Field(
        ClassicalSegmenterConfig(), description="thresholds of the classical segmenter"
    )
    pipeline: set_elsewhere(PipelineConfig, _PER_CAMERA) = Field(
        PipelineConfig(),
        description="the camera line pipeline: mask filter, PPHT, clustering, refit, depth check",
    )
    vehicles: VehicleConfig = Field(
        VehicleConfig(stride=4, max_range=9.0),
        description="vehicle footprint detection (both sources); RGB-D depth subsampled by 4 and cut at 9 m "
        "(the depth noise grows with range)",
    )

    @model_validator(mode="after")
    def _ground_rel(self) -> PerceptionConfig:
        if self.ground_check and self.pipeline.ground_rel is None:
            raise ValueError(
                "pipeline.ground_rel is None but ground_check is on: set ground_check = false to switch "
                "the depth check off"
            )
        return self


class LocalisationConfig(Strict):
    """``[stack.localisation]``: dead reckoning + GNSS (the EKF) and 2D LiDAR SLAM."""

    slam: bool = Field(
        True, description="2D LiDAR SLAM gives the pose (the EKF seeds it and covers degenerate scans)"
    )
    gnss: bool = Field(True, description="fuse GNSS fixes in the EKF (used when SLAM is off)")
    ekf: set_elsewhere(
        EkfConfig,
        {"wheelbase": "robot.geometry.wheelbase", "gnss_lever_arm": "robot.sensors.gnss.mount"},
    ) = Field(EkfConfig(), description="noise model and GNSS gating of the EKF")
    lidar_slam: SlamConfig = Field(SlamConfig(), description="scan registration, keyframes, loop closure")


# ``--occupancy-source`` of `spr run` / `spr patrol` → (stack.perception.vehicle_source,
# stack.mapping.occupancy_source)
OCCUPANCY_SOURCES = {
    "camera": ("camera", "footprints"),
    "rgbd": ("rgbd", "footprints"),
    "lrf": ("none", "lrf"),
    "fused": ("rgbd", "fused"),
}


class MappingConfig(Strict):
    """``[stack.mapping]``: the line map, vehicles and occupancy, the LRF inspection, spots."""

    spot_period: float = Field(
        2.0, gt=0.0, description="[s] with live_spots, re-detect spots from the map this often"
    )
    live_spots: bool = Field(
        False,
        description="re-detect spots every spot_period during the patrol (a recorder gets them at its own "
        "rate; they are always detected when a snapshot is taken)",
    )
    vehicle_aware_lines: bool = Field(
        True,
        description="read the marking map out with the mapped vehicles: drop 'lines' lying under a car "
        "(under_vehicles), join pieces of a line that cars hide in between (hidden_gaps)",
    )
    occupancy_source: Literal["footprints", "lrf", "fused"] = Field(
        "fused",
        description="spot occupancy from vehicle footprints, the vertical LRF's object points, or both; "
        "lrf is the laser inspection mode: markings and spots too come from the LRF alone",
    )
    line_map: LineMapConfig = Field(
        LineMapConfig(min_support=2),
        description="association gates; map segments seen fewer than min_support times are left out",
    )
    occupancy: OccupancyConfig = Field(
        OccupancyConfig(eps=0.5, min_confidence=0.5),
        description="vehicle tracks (DBSCAN of footprint centres) and the overlap that occupies a spot",
    )
    inspection: InspectionConfig = Field(
        InspectionConfig(), description="the vertical LRF's inspection grid and guideline map"
    )
    spots: SpotConfig = Field(SpotConfig(), description="plausible geometry of stalls and lines")
    hidden_gaps: BridgeConfig = Field(
        BridgeConfig(), description="joining pieces of a line across a gap that mapped vehicles hide"
    )
    under_vehicles: UnderVehicleConfig = Field(
        UnderVehicleConfig(), description="dropping 'lines' that lie along a mapped car inside its footprint"
    )
    junctions: JunctionConfig = Field(
        JunctionConfig(), description="moving line ends that run into another line onto its centre line"
    )
    pair_blurs: PairBlurConfig = Field(
        PairBlurConfig(), description="dropping a line that runs between the two lines of a double line"
    )
    covered: CoveredConfig = Field(
        CoveredConfig(), description="dropping a short line that lies along longer ones (a junction's crumbs)"
    )
    structure: StructureConfig = Field(
        StructureConfig(),
        description="static structure in the LiDAR map (walls, fences, buildings) that is no vehicle",
    )


class StackConfig(Strict):
    perception: PerceptionConfig = PerceptionConfig()
    localisation: LocalisationConfig = LocalisationConfig()
    mapping: MappingConfig = MappingConfig()
    patrol: PatrolConfig = PatrolConfig()
    follow_rate_hz: float = Field(
        50.0, gt=0.0, le=1000.0, description="path follower rate (loops run every tick)"
    )
    safety: SafetyConfig = SafetyConfig()


def pipeline_config_for(mount, p: PerceptionConfig) -> PipelineConfig:
    """Pipeline config of one camera: ``p.pipeline`` with the BEV box from ``bev_near`` to ``bev_far``
    ahead of the camera's ground point and ``bev_half_width`` across, as the axis-aligned ``base_link``
    box around it, and the mask filter's crop to match."""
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
    spec = BevSpec(float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]), p.bev_resolution)
    lateral = float(np.abs(xy[:, 1]).max())
    return replace(
        p.pipeline,
        bev=spec,
        mask_filter=replace(p.pipeline.mask_filter, max_range=p.bev_far, max_lateral=lateral),
        ground_rel=p.pipeline.ground_rel if p.ground_check else None,
    )


def requirements(
    robot_cfg: RobotConfig, cfg: StackConfig, slam: bool, lrf_used: bool, cameras: tuple[str, ...]
) -> tuple[tuple[Requirement, ...], dict[str, str]]:
    """The sensors the stack relies on, what each is for and what its loss brings, and the causes of a
    degraded mode from the start (a protection without its sensor)."""
    s, safety = robot_cfg.sensors, cfg.safety
    reqs = [
        Requirement("drive", "the speed loop", "latch", safety.sensor_timeout),
        Requirement(
            "steering",
            "the steering loop",
            "latch",
            safety.sensor_timeout,
            frozen_after=frozen_count(robot_cfg.steering.encoder_noise_counts),
        ),
    ]
    degraded = {}
    if s.lidar.enabled and safety.obstacle_stop:
        reqs.append(Requirement("lidar", "the obstacle stop", "stop", safety.lidar_timeout, from_start=True))
    elif s.lidar.enabled:
        reqs.append(Requirement("lidar", "SLAM" if slam else "nothing", "degrade" if slam else "log"))
    elif safety.obstacle_stop:
        degraded["obstacle stop"] = "the obstacle stop has no LiDAR (robot.sensors.lidar.enabled = false)"
    gnss_used = not slam and cfg.localisation.gnss
    if s.imu.enabled:
        reqs.append(Requirement("imu", "the EKF's yaw rate", "degrade"))
    if s.gnss.enabled:
        reqs.append(
            Requirement(
                "gnss", "the EKF's fixes" if gnss_used else "nothing", "degrade" if gnss_used else "log"
            )
        )
    if s.lrf.enabled:
        reqs.append(
            Requirement(
                "lrf", "the LRF inspection" if lrf_used else "nothing", "degrade" if lrf_used else "log"
            )
        )
    reqs += [Requirement(f"camera:{n}", "markings and vehicles", "degrade") for n in cameras]
    reqs.append(Requirement("odom", "the EKF's odometry", "degrade"))
    return tuple(reqs), degraded


def make_segmenter(p: PerceptionConfig):
    if p.segmenter == "classical":
        return ClassicalSegmenter(p.classical)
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

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        """Time the block under ``name``."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.add(name, time.perf_counter() - t0)


class RateGate:
    """Lets a periodic job run at most every ``period`` [s] of stack time: ``due(now)`` is True (and
    counts as a run) when ``period`` has passed since the last run; the first call is always due."""

    def __init__(self, period: float) -> None:
        self.period = period
        self.last = -math.inf

    def due(self, now: float) -> bool:
        if now - self.last < self.period - 1e-9:
            return False
        self.last = now
        return True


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


def camera_mounts(robot_cfg: RobotConfig, cfg: StackConfig) -> dict:
    """The mounts of the robot's enabled cameras by name; ConfigError when the stack's
    ``perception.cameras`` names one the robot does not have enabled."""
    mounts = {c.name: c.mount.to_mount() for c in robot_cfg.sensors.cameras if c.enabled}
    missing = [n for n in cfg.perception.cameras if n not in mounts]
    if missing:
        raise ConfigError(
            f"stack.perception.cameras: {missing} not among the robot's enabled cameras {sorted(mounts)}"
        )
    for i, cam in enumerate(robot_cfg.sensors.cameras):
        if cam.name in cfg.perception.cameras and cam.enabled:
            problem = _ground_view_problem(cam, cfg.perception)
            if problem:
                raise ConfigError(f"robot.sensors.cameras.{i}.mount: camera {cam.name!r} {problem}")
    return mounts


def _ground_view_problem(cam, p: PerceptionConfig, n: int = 21) -> str:
    """Why the perception camera ``cam`` (a ``CameraConfig``) could map nothing ("" when it can): it is not
    above the ground, or no point of its bird's-eye box (``pipeline_config_for``) is in its image."""
    from perception.camera import project_points

    m = cam.mount
    if not m.z > 0.0:
        return f"is not above the ground (z = {m.z} m; base_link is on the ground)"
    mount, intr = m.to_mount(), cam.intrinsics()
    b = pipeline_config_for(mount, p).bev
    gx, gy = np.meshgrid(np.linspace(b.x_min, b.x_max, n), np.linspace(b.y_min, b.y_max, n))
    uv = project_points(np.column_stack((gx.ravel(), gy.ravel(), np.zeros(gx.size))), intr, mount)
    with np.errstate(invalid="ignore"):
        seen = (uv[:, 0] >= 0) & (uv[:, 0] < intr.width) & (uv[:, 1] >= 0) & (uv[:, 1] < intr.height)
    if not seen.any():
        return (
            "sees none of the ground it maps (stack.perception.bev_near..bev_far ="
            f" {p.bev_near}..{p.bev_far} m ahead, bev_half_width = {p.bev_half_width} m;"
            f" mount pitch_deg = {m.pitch_deg}, yaw_deg = {m.yaw_deg})"
        )
    return ""


class Stack:
    def __init__(
        self,
        robot_cfg: RobotConfig,
        cfg: StackConfig,
        route: np.ndarray | None,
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
        loc = cfg.localisation
        gm = robot_cfg.sensors.gnss.mount
        ekf = loc.ekf.model_copy(update={"wheelbase": g.wheelbase, "gnss_lever_arm": (gm.x, gm.y)})
        self.ekf = DeadReckoningEKF(ekf, start_pose)
        self.fusion = SensorFusion(self.ekf)
        self.fused: Counter[str] = Counter()  # readings given to the EKF, and those it was not given (why)
        self.slam = None
        if loc.slam and robot_cfg.sensors.lidar.enabled:
            self.slam = LidarSlam(loc.lidar_slam, initial_pose=start_pose)
        self._slam_pose: Pose2 | None = None
        self._slam_odom = start_pose
        # 2. perception: one segmenter, one pipeline per camera (its BEV region follows the mount)
        p = cfg.perception
        segmenter = make_segmenter(p)
        mounts = camera_mounts(robot_cfg, cfg)
        self.pipelines = {
            n: Pipeline(
                pipeline_config_for(mounts[n], p), segmenter, vehicle_detector=self._vehicle_detector()
            )
            for n in p.cameras
        }
        self._perception_gate = RateGate(1.0 / p.rate_hz)
        self._executor: ThreadPoolExecutor | None = None  # the perception worker (workers = 2), lazily
        self._pending: _PendingFrame | None = None  # the frame the worker has, until its result is due
        self._now = -math.inf  # the stamp of the last tick
        # 3. mapping
        m = cfg.mapping
        self.line_map = LineMap(m.line_map)
        self.tracks = VehicleTracker(m.occupancy)
        self.spots: list[Spot] = []
        self._vehicles: tuple[tuple[int, int], list] | None = None  # (keyframes, footprints): the map then
        self.inspector = None
        if m.occupancy_source in ("lrf", "fused"):
            if not robot_cfg.sensors.lrf.enabled:
                raise ConfigError(
                    f"stack.mapping.occupancy_source = {m.occupancy_source!r} needs robot.sensors.lrf.enabled"
                )
            self.inspector = LrfInspector(m.inspection)
        self._spot_gate = RateGate(m.spot_period)
        # 4. control
        # no route (a log replayed for its map and trajectory): the stack holds the robot still
        self.patrol = None if route is None else PatrolDriver(route, cfg.patrol, g.wheelbase, g.max_steer)
        cams = () if self.laser_only else tuple(p.cameras)
        needs, degraded = requirements(
            robot_cfg, cfg, self.slam is not None, self.inspector is not None, cams
        )
        if self.patrol is None:  # nothing is driven: no protection is missing
            degraded = {}
        self.safety = SafetyLayer(robot_cfg, cfg.safety, self.faults, needs, degraded)
        self.lowlevel = LowLevelController(robot_cfg)
        self._follow_gate = RateGate(1.0 / cfg.follow_rate_hz)
        self._wheel_speed: float | None = None
        self._steer: float | None = None
        self._path: list[tuple[float, float, float, float]] = []
        self._ekf_path: list[tuple[float, float, float, float]] = []
        self.perception_frames = 0

    # ----------------------------------------------------------------------------- components
    def _vehicle_detector(self):
        p = self.cfg.perception
        if p.vehicle_source == "none":
            return None
        if p.vehicle_source == "rgbd":
            return _RgbdVehicles(p.vehicles, p.rgbd_every)
        return _MonoVehicles(p.vehicles)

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
        now = self._now = frame.stamp
        self.rec.set_time(now)
        frame = self.safety.screen(frame, now)  # 0. unusable readings out, lost sensors noted
        with self.timing.stage("estimation"):
            self._estimate(frame, now)  # 1. EKF: predict on odometry and yaw rate, fuse gated GNSS
        if frame.lidar is not None and self.slam is not None:
            with self.timing.stage("slam"):
                self._guarded("slam", now, self._register, frame.lidar, now)  # 1b. SLAM on the LiDAR scan
        pose = self.pose
        if frame.lrf is not None and self.inspector is not None:
            with self.timing.stage("lrf"):
                self._guarded("lrf inspection", now, self.inspector.add, frame.lrf, pose)  # 1c. LRF grid
        if self._pending is not None and now >= self._pending.due - 1e-9:
            self._collect(now)  # 2.+3. the worker's frame (pipelined), mapped at the pose of its time
        if frame.cameras and not self.laser_only and self._perception_gate.due(now):
            self._perceive(frame, pose)  # 2.+3. perception and mapping (timed per stage inside)
        if self._spots_due(now):
            with self.timing.stage("spots"):
                segs = self.update_spots()  # 3b. spots from the map (snapshot() detects them anyway)
            self._show_map(segs)
        with self.timing.stage("control"):
            cmd = self._control(frame, pose, now)  # 4. patrol driver → safety layer → low-level loops
        self._log_pose(now, pose)
        return cmd

    def _estimate(self, frame: SensorFrame, now: float) -> None:
        """Every reading of the frame into the EKF at its own stamp, in stamp order (``SensorFusion``)."""
        g = self.robot_cfg.geometry
        loc, fuse, counts = self.cfg.localisation, self.fusion, self.fused
        readings = [
            r for r in (frame.steering, frame.drive, frame.odom, frame.imu, frame.gnss) if r is not None
        ]
        for r in sorted(readings, key=lambda r: r.stamp):
            if r is frame.steering:
                self._steer = r.angle
                fuse.steering(r.stamp, r.angle)
                counts["steering"] += 1
            elif r is frame.drive:
                self._wheel_speed = speed_from_rpm(r.rpm, r.gear_ratio, g.tire_radius)
                fuse.wheels(r.stamp, self._wheel_speed)
                counts["wheel speed"] += 1
            elif r is frame.odom:
                if self._steer is not None:
                    counts["odometry unused (steering encoder)"] += 1
                    continue
                self._wheel_speed = r.v
                fuse.odometry(r.stamp, r.v, r.yaw_rate)
                counts["odometry"] += 1
            elif r is frame.imu:
                yaw = var = None
                if loc.ekf.imu_yaw and r.orientation is not None:
                    yaw, var = yaw_in_base(r.orientation, r.mount, r.orientation_cov)
                fuse.imu(r.stamp, yaw_rate_in_base(r.gyro, r.mount), yaw, var)
                counts["imu"] += 1
            elif r.quality <= 0:
                counts["gnss unused (no fix)"] += 1
            elif not loc.gnss or self.slam is not None:
                # With SLAM the EKF is pure dead reckoning: it seeds scan registration with relative
                # motion, and GNSS jumps (0.5 m noise) would only be motion SLAM has to undo.
                counts["gnss unused (" + ("SLAM on" if loc.gnss else "localisation.gnss off") + ")"] += 1
            else:
                xy = self.projection.to_local([[r.lon, r.lat]])[0]
                fuse.gnss(r.stamp, xy, r.std_m, r.covariance)
                counts["gnss"] += 1

    def _register(self, scan, now: float) -> None:
        """SLAM's pose at this scan, seeded with the odometry pose it is carried forward with."""
        self._slam_odom = self.ekf.pose()
        self._slam_pose = self.slam.update(scan_points_of(scan), self._slam_odom, now).pose

    def _guarded(self, stage: str, now: float, fn, *args):
        """``fn(*args)``; an exception is logged and degrades the robot until ``stage`` works again
        (returns None then)."""
        try:
            out = fn(*args)
        except Exception as err:  # a failing stage must not stop the robot: it runs degraded
            self._settle(stage, now, err)
            return None
        self._settle(stage, now, None)
        return out

    def _settle(self, stage: str, now: float, err: Exception | None) -> None:
        """The safety layer told how ``stage`` went: ``err`` degrades the robot (logged), None recovers."""
        if err is None:
            self.safety.recover(stage, now)
        else:
            self.safety.degrade(stage, now, f"{type(err).__name__}: {err}")

    def _perceive(self, frame: SensorFrame, pose: Pose2) -> None:
        now = frame.stamp
        cams = [
            (name, cam) for name in self.cfg.perception.cameras if (cam := frame.camera(name)) is not None
        ]
        if self.cfg.perception.workers > 1:
            self._submit(now, pose, cams)
            return
        for name, cam in cams:
            with self.timing.stage("perception"):
                res = self._guarded(
                    "perception",
                    now,
                    self.pipelines[name].step,
                    cam.image,
                    cam.intrinsics,
                    cam.extrinsics,
                    cam.depth,
                )
            if res is not None:
                self._take(name, cam, res, pose, now)

    def _take(self, name: str, cam, res, pose: Pose2, now: float) -> None:
        """One camera's perception result into the maps at ``pose`` (the pose of the frame's time)."""
        for k, v in res.timing.items():
            if k != "total":
                self.timing.add(f"perception.{k}", v)
        with self.timing.stage("mapping"):
            self._guarded("mapping", now, self._map, res, pose)
        self.perception_frames += 1
        with self.recording():
            self.rec.log_camera(name, cam.image, res.mask)
            self.rec.log_bev(name, res.bev, _segments_px(res.lines, self.pipelines[name].config.bev))

    # ----------------------------------------------------------------------------- pipelined perception
    def _submit(self, now: float, pose: Pose2, cams: list) -> None:
        """The frame's cameras to the perception worker; their results are due one perception period
        later (:meth:`_collect`), whatever the worker's speed, so the run does not depend on thread
        timing. Each camera's ``step`` is looked up here, on the loop's thread, at the frame's time."""
        if self._pending is not None:  # not due yet (a frame earlier than the rate): it comes first
            self._collect(now)
        if not cams:
            return
        if self._executor is None:
            self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="spr-perception")
        steps = [(self.pipelines[name].step, cam) for name, cam in cams]
        future = self._executor.submit(_run_pipelines, steps)
        due = now + 1.0 / self.cfg.perception.rate_hz
        self._pending = _PendingFrame(now, due, pose, tuple(cams), future)

    def _collect(self, now: float) -> None:
        """The pending frame's results (waiting for the worker if it is not done) into the maps at the
        pose of the frame's time; a camera whose pipeline raised degrades the robot as in the loop."""
        job, self._pending = self._pending, None
        with self.timing.stage("perception wait"):  # the loop's time on perception: waiting, if at all
            outcomes = job.future.result()
        if self.rec.active:
            self.rec.set_time(job.stamp)  # the camera layers at the frame's time
        for (name, cam), (res, err, seconds) in zip(job.cameras, outcomes):
            self.timing.add("perception.worker", seconds)  # the worker's, beside the loop's stages
            self._settle("perception", now, err)
            if res is not None:
                self._take(name, cam, res, job.pose, now)
        if self.rec.active:
            self.rec.set_time(now)

    def close(self, consume: bool = True) -> None:
        """End the pipelined perception: the pending frame mapped (``consume``, at the last tick's time)
        or dropped, and the worker thread joined. A serial stack has nothing to end; a stack stepped
        again after it starts a new worker."""
        try:
            if self._pending is not None:
                if consume:
                    self._collect(self._now)
                else:
                    self._pending.future.cancel()
                    self._pending = None
        finally:
            self._pending = None
            if self._executor is not None:
                self._executor.shutdown(wait=True, cancel_futures=True)
                self._executor = None

    def recording(self):
        """Times the recorder's calls under ``recording`` (a null recorder's add no row)."""
        return self.timing.stage("recording") if self.rec.active else nullcontext()

    def _spots_due(self, now: float) -> bool:
        """Spots are re-detected during the patrol when the recorder wants the map layers (at its own
        rate), and every ``mapping.spot_period`` with ``mapping.live_spots``."""
        recorder_wants = self.rec.map_due(now)
        return (self.cfg.mapping.live_spots and self._spot_gate.due(now)) or recorder_wants

    def _map(self, res, pose: Pose2) -> None:
        self.line_map.update(res.lines, pose)
        self.tracks.add(res.footprints, pose)

    def _log_pose(self, now: float, pose: Pose2) -> None:
        self._path.append((now, pose.x, pose.y, pose.yaw))
        odom = self.ekf.pose()
        self._ekf_path.append((now, odom.x, odom.y, odom.yaw))
        with self.recording():
            self.rec.log_pose("estimated", pose)

    @property
    def laser_only(self) -> bool:
        """The laser inspection mode: markings, spots and occupancy from the vertical LRF alone (camera
        frames, if any arrive, are not processed)."""
        return self.cfg.mapping.occupancy_source == "lrf" and self.inspector is not None

    def vehicles(self) -> list:
        """The vehicle map: the fused footprint tracks less what the LiDAR (SLAM) map shows to be static
        structure (walls, fences, buildings' faces: ``mapping.occupancy.drop_structure``)."""
        cars = self.tracks.vehicles()
        if self.slam is None or not cars:
            return cars
        key = (len(self.slam.keyframes), len(self.tracks))  # neither changed: the same map
        if self._vehicles is None or self._vehicles[0] != key:
            points = self.slam.map_points()
            self._vehicles = (key, drop_structure(cars, points, self.cfg.mapping.structure))
        return list(self._vehicles[1])

    def map_segments(self) -> list[LineSegment]:
        """The marking map in ``map``: the camera line map (read out with the boxes standing on the lot unless
        ``mapping.vehicle_aware_lines`` is off: no lines under a car, pieces a car hides joined, ends at
        the line they run into; less the blurs of double lines and the short pieces of paint that lie along
        longer lines), or the LRF's guideline map in laser-only mode."""
        if self.laser_only:
            return self.inspector.marking_segments()
        m = self.cfg.mapping
        segs = self.line_map.segments()
        if m.vehicle_aware_lines:
            # what hides paint is whatever stands on the lot, a car seen from one side included
            cars = [v.corners() for v in self.tracks.boxes()]
            segs = bridge_hidden_gaps(drop_under_vehicles(segs, cars, m.under_vehicles), cars, m.hidden_gaps)
            segs = extend_hidden_ends(segs, cars, m.hidden_gaps)
            segs = snap_ends(trim_overshoots(segs, m.junctions), m.junctions)
        return drop_covered(drop_pair_blurs(segs, m.pair_blurs), m.covered)

    def update_spots(self) -> list[LineSegment]:
        """Re-detect the spots from the marking map; returns the map segments they were detected on."""
        segs = self.map_segments()
        self.spots = detect_spots(segs, self.cfg.mapping.spots)
        return segs

    def _show_map(self, segs: list[LineSegment]) -> None:
        """The map layers to an active recorder (their occupancy is computed for it)."""
        if not self.rec.active:
            return
        with self.recording():
            self.rec.log_map(
                [np.array([s.p0, s.p1]) for s in segs],
                [(s.polygon, o) for s, o in zip(self.spots, self.occupancy()[0])],
                [v.corners() for v in self.vehicles()],
            )

    def occupancy(self) -> tuple[list[bool], list[float]]:
        """Per detected spot (occupied, confidence) from the configured source."""
        m = self.cfg.mapping
        res = occupancy(self.spots, self.vehicles(), m.occupancy.overlap_threshold)
        if self.inspector is not None and self.spots:
            laser = self.inspector.occupancy(
                [s.polygon for s in self.spots], [s.entrance for s in self.spots]
            )
            res = laser_only(laser) if m.occupancy_source == "lrf" else fuse(res, laser)
        return [r[0] for r in res], [r[1] for r in res]

    def _control(self, frame: SensorFrame, pose: Pose2, now: float) -> ActuatorCommand:
        if self._follow_gate.due(now):  # path follower at its own rate
            sp = (
                PatrolSetpoints(0.0, 0.0)
                if self.patrol is None
                else self.patrol.update(pose, self._wheel_speed or 0.0)
            )
            self.safety.setpoint(sp.speed, sp.steer, now)
        ahead = self.patrol.path_ahead(pose) if frame.lidar is not None and self.patrol is not None else None
        safe = self.safety.update(frame, now, ahead)
        cmd = self.lowlevel.update(frame, safe.speed, safe.steer, now)
        return self.safety.filter(cmd)

    # ----------------------------------------------------------------------------- results
    @property
    def done(self) -> bool:
        return self.patrol is not None and self.patrol.done

    def snapshot(self) -> StackSnapshot:
        segs = self.update_spots()
        self._show_map(segs)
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
        sampled = snap.path[::step]
        times = [round(float(t), 3) for t in sampled[:, 0]]  # [s] one per position
        feats.append(geojson.path_feature("path", sampled[:, 1:3], proj, times_s=times))
    return geojson.feature_collection(feats, proj)


@dataclass(frozen=True)
class _PendingFrame:
    """A frame the perception worker has: its stamp, when its results are due, the pose of its time,
    its (name, CameraImage) pairs and the worker's future of :func:`_run_pipelines`."""

    stamp: float
    due: float
    pose: Pose2
    cameras: tuple
    future: Future


def _run_pipelines(steps: list) -> list[tuple]:
    """The perception worker's job: each ``(pipeline step, CameraImage)`` in turn; per camera
    ``(result, None, seconds)``, or ``(None, exception, seconds)`` when its pipeline raised."""
    out = []
    for step, cam in steps:
        t0 = time.perf_counter()
        try:
            res, err = step(cam.image, cam.intrinsics, cam.extrinsics, cam.depth), None
        except Exception as e:  # reported on the loop's thread, as the loop reports its own stages'
            res, err = None, e
        out.append((res, err, time.perf_counter() - t0))
    return out


def _segments_px(lines, spec) -> list[np.ndarray]:
    """Segments in base_link -> BEV pixel (col, row) polylines for the recorder."""
    return [spec.base_to_bev(np.array([s.p0, s.p1]))[:, ::-1] for s in lines]


class _MonoVehicles:
    """Footprints from the segmentation mask's vehicle pixels (ground contact + IPM)."""

    def __init__(self, config: VehicleConfig) -> None:
        self.config = config

    def detect(self, mask, intrinsics, mount, depth=None):
        return detect_vehicles_mono(mask, intrinsics, mount, self.config)


class _RgbdVehicles:
    """Footprints from the aligned depth image (ground removal, clustering, L-shape box fit), on every
    ``every``-th frame of a camera."""

    def __init__(self, config: VehicleConfig, every: int) -> None:
        self.config = config
        self.every = every
        self._n = 0

    def detect(self, mask, intrinsics, mount, depth=None):
        self._n += 1
        if depth is None or self._n % self.every:
            return []
        return detect_vehicles_rgbd(depth, intrinsics, mount, self.config)
