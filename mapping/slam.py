"""2D LiDAR SLAM: scan-to-map registration seeded by odometry, keyframes, GTSAM pose graph with loop closures.

The step of :class:`LidarSlam`, once per scan (points already in ``base_link``)::

    predicted = pose ∘ (odom_prev⁻¹ ∘ odom)            # seed from the EKF / odometry
    if degenerate(scan): pose = predicted              # too few points or an ill-conditioned Hessian
    else: pose = register(scan, local_map, predicted)  # small_gicp GICP against the last keyframes
    if far enough from the last keyframe:
        add keyframe; between factor to the previous one; search a loop closure among older keyframes
        near the pose (registration against their submap, fitness gate); iSAM2 update; rebuild local map

Frames: ``map`` is the frame of the first pose (``initial_pose`` or the odometry pose at the first scan);
all poses are of ``base_link`` in ``map``.  Scans are flattened to the ground plane (z dropped after the
3D mount transform; fine for a horizontal LiDAR).

Registration back-end: measured on the synthetic parking-lot scans of ``tests/mapping/test_slam.py``
(720 beams over 360°, 1 cm range noise, 1 % dropouts, 30 m range; scan i registered to the last 8 scans at
their true poses, seeded by a drifting odometry increment; 142 scans; scan at 0.2 m voxels, map at 0.1 m;
one thread; ``python tests/mapping/test_slam.py``).  Timings were taken on the shared 2-core machine at a
load average of 11–13, so absolute times are inflated several-fold; the ratios are what matters::

    back-end                            mean/max error [mm]  mean yaw err [deg]  align [ms/scan]  target [ms]
    small_gicp GICP (2D points extruded)  1.3 / 4.0            0.003               7.4 – 10.3       12.4
    small_gicp point-to-point ICP         9.3 / 22.5           0.035               1.1              0.3
    KISS-ICP registration (voxel map)     8.1 / 19.6           0.026               12.0             0.3

    full LidarSlam on the 1.3-lap test loop (386 scans): keyframe ATE 5 mm (GICP), 23 mm (ICP), 20 mm (KISS);
    mean update 14 ms (GICP), 10 ms (ICP), 20 ms (KISS), same load.
    sim.sensors.lidar scans of the default lot (robot placed along its 439 m route every 0.15 m, odometry
    with 2 % scale error and 0.004 rad/m heading drift): keyframe ATE 9.6 mm vs 29 m for the odometry,
    72 loop closures, no degenerate scan, update 21 ms median at a load average of ~12.

On the default lot in closed loop (`spr run --occupancy-source lrf`, the SLAM pose driving the robot), the
scan registered at 0.05 m voxels instead of 0.2 m gives an ATE of 3.8 mm instead of 9.4 mm (0.1 m: 7.1 mm;
the map at 0.05 m instead of 0.1 m makes it worse, 15 mm: GICP's covariances from 8 neighbours that close
are noise); the run's real-time factor did not drop (2.8 vs 2.5 without cameras).

small_gicp GICP is the default: 6–7× more accurate than either point-to-point method, and it is faster than
KISS-ICP's registration on these 2D scans; the target (local map) is rebuilt only once per keyframe.  Use
``backend="small_icp"`` where time matters more than millimetres (still far inside the 0.10 m ATE target).
GICP needs the covariance of a surface around each point: a flat scan has two null directions (z and the
normal) that small_gicp's plane regularisation cannot tell apart, so each 2D point is *extruded* into copies
at ``extrude_heights``, which makes every wall a vertical plane; the 3D result is projected back to SE(2).

Degeneracy (e.g. one wall only, a corridor, an open lot) is checked from the scan alone: 2D normals by PCA
of neighbours, the point-to-line information ``A = Σ J Jᵀ`` with ``J = [n_x, n_y, (p × n) / L]`` and
its smallest eigenvalue (the information along the weakest direction, in "points' worth"); below
``min_information`` or with fewer than ``min_points`` points the scan is not used and the pose follows
the odometry prediction.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Protocol

import gtsam
import numpy as np
import small_gicp
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial import cKDTree

from perception.geometry import Mount, Pose2, wrap_angle


class SlamConfig(BaseModel):
    """Parameters of :class:`LidarSlam` (lengths [m], angles [rad])."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    backend: Literal["small_gicp", "small_icp", "kiss_icp"] = "small_gicp"
    voxel: float = Field(0.1, gt=0.0, description="[m] downsampling of keyframe scans and maps")
    source_voxel: float = Field(
        0.05,
        gt=0.0,
        description="[m] downsampling of the scan being registered (0.05: about every beam beyond 6 m)",
    )
    extrude_heights: tuple[float, ...] = Field((-0.1, 0.1), description="[m] GICP: z of each copy of a point")
    gicp_neighbours: int = Field(8, ge=4, description="neighbours for GICP covariances")
    max_correspondence: float = Field(0.5, gt=0.0, description="[m] registration correspondence distance")
    max_iterations: int = Field(30, ge=1)
    kiss_kernel: float = Field(0.1, gt=0.0, description="[m] KISS-ICP robust kernel scale")
    max_correction: tuple[float, float] = Field(
        (1.0, 0.3), description="largest accepted registration - prediction difference: [m], [rad]"
    )
    min_fitness: float = Field(0.5, ge=0.0, le=1.0, description="inlier share (within inlier_dist) to accept")
    inlier_dist: float = Field(0.15, gt=0.0, description="[m]")
    min_points: int = Field(60, ge=3, description="fewer scan points -> degenerate")
    min_information: float = Field(12.0, ge=0.0, description="smallest eigenvalue of the scan information")
    info_length: float = Field(5.0, gt=0.0, description="[m] L scaling rotation in the information matrix")
    normal_neighbours: int = Field(8, ge=3)
    keyframe_distance: float = Field(1.0, gt=0.0, description="[m]")
    keyframe_yaw: float = Field(0.25, gt=0.0, description="[rad]")
    local_map_keyframes: int = Field(8, ge=1)
    scan_sigma: tuple[float, float, float] = Field(
        (0.02, 0.02, 0.004), description="between factor of registered keyframes: x, y [m], yaw [rad]"
    )
    odom_sigma_per_m: tuple[float, float, float] = Field(
        (0.05, 0.05, 0.02), description="between factor after degenerate scans, per metre travelled"
    )
    loop_radius: float = Field(6.0, gt=0.0, description="[m] search radius for loop candidates")
    loop_min_travel: float = Field(15.0, gt=0.0, description="[m] path length since the candidate")
    loop_submap: int = Field(2, ge=0, description="keyframes either side of the candidate in its submap")
    loop_min_fitness: float = Field(0.75, ge=0.0, le=1.0)
    loop_max_rmse: float = Field(0.06, gt=0.0, description="[m] RMS of inlier distances")
    loop_max_correction: tuple[float, float] = Field((3.0, 0.5), description="[m], [rad]")
    loop_sigma: tuple[float, float, float] = (0.03, 0.03, 0.006)
    loop_every: int = Field(3, ge=1, description="keyframes between loop-closure searches after a closure")


# ----------------------------------------------------------------------------------------- scan geometry
def scan_points(
    ranges, angle_min: float, angle_increment: float, range_min: float, range_max: float, mount: Mount
) -> np.ndarray:
    """Valid beams of a planar scan -> (N, 2) points [m] in ``base_link`` (x, y; z dropped).

    Beam i points along ``angle_min + i * angle_increment`` [rad] in the sensor frame (x forward, y left);
    ranges outside ``[range_min, range_max]`` or non-finite are dropped; the 3D mount is applied first."""
    r = np.asarray(ranges, dtype=float).ravel()
    a = angle_min + angle_increment * np.arange(r.size)
    ok = np.isfinite(r) & (r >= range_min) & (r <= range_max)
    r, a = r[ok], a[ok]
    p = np.column_stack((r * np.cos(a), r * np.sin(a), np.zeros_like(r)))
    return (p @ mount.rotation.T + mount.translation)[:, :2]


def scan_points_of(scan) -> np.ndarray:
    """:func:`scan_points` of any object with a LaserScan's fields (``ranges``, ``angle_min``, ...)."""
    return scan_points(
        scan.ranges, scan.angle_min, scan.angle_increment, scan.range_min, scan.range_max, scan.mount
    )


def voxel_downsample(xy: np.ndarray, voxel: float) -> np.ndarray:
    """One point (the centroid) per occupied voxel [m] of (N, 2) points."""
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    if len(xy) == 0:
        return xy
    ij = np.floor(xy / voxel).astype(np.int64)
    ij -= ij.min(axis=0)
    keys = ij[:, 0] * (int(ij[:, 1].max()) + 1) + ij[:, 1]
    _, inv = np.unique(keys, return_inverse=True)
    n = int(inv.max()) + 1
    cnt = np.bincount(inv, minlength=n)
    return np.column_stack((np.bincount(inv, xy[:, 0], n), np.bincount(inv, xy[:, 1], n))) / cnt[:, None]


def scan_information(xy: np.ndarray, k: int = 8, length: float = 5.0) -> tuple[float, np.ndarray]:
    """Smallest eigenvalue and eigenvector (x, y, yaw·L) of the point-to-line information of a scan.

    Normals from PCA of each point's ``k`` nearest neighbours (closed-form 2×2), kept where the
    neighbourhood is line-like; ``J = [n_x, n_y, (p × n) / L]``, ``A = Σ J Jᵀ``.  A direction along which
    the scan does not constrain the pose (the axis of a corridor, a single wall) has an eigenvalue near 0."""
    if len(xy) < k + 1:
        return 0.0, np.zeros(3)
    _, idx = cKDTree(xy).query(xy, k=k)
    nb = xy[idx]
    d = nb - nb.mean(axis=1, keepdims=True)
    cxx, cyy, cxy = (d[..., 0] ** 2).mean(1), (d[..., 1] ** 2).mean(1), (d[..., 0] * d[..., 1]).mean(1)
    half_tr, det = 0.5 * (cxx + cyy), cxx * cyy - cxy**2
    disc = np.sqrt(np.maximum(half_tr**2 - det, 0.0))
    lam_min, lam_max = half_tr - disc, half_tr + disc
    theta = 0.5 * np.arctan2(2.0 * cxy, cxx - cyy) + 0.5 * np.pi  # normal = minor axis
    flat = lam_min < 0.1 * np.maximum(lam_max, 1e-12)
    n = np.column_stack((np.cos(theta[flat]), np.sin(theta[flat])))
    p = xy[flat]
    J = np.column_stack((n, (p[:, 0] * n[:, 1] - p[:, 1] * n[:, 0]) / length))
    ev, evec = np.linalg.eigh(J.T @ J)
    return float(ev[0]), evec[:, 0]


def pose_to_matrix(p: Pose2) -> np.ndarray:
    t = np.eye(4)
    c, s = np.cos(p.yaw), np.sin(p.yaw)
    t[:2, :2] = [[c, -s], [s, c]]
    t[:2, 3] = p.x, p.y
    return t


def matrix_to_pose(t: np.ndarray) -> Pose2:
    return Pose2(float(t[0, 3]), float(t[1, 3]), float(np.arctan2(t[1, 0], t[0, 0])))


def rel_dist_exceeds(p: Pose2, dist: float) -> bool:
    return bool(np.hypot(p.x, p.y) > dist)


def _to_gtsam(p: Pose2) -> gtsam.Pose2:
    return gtsam.Pose2(p.x, p.y, p.yaw)


def _from_gtsam(p: gtsam.Pose2) -> Pose2:
    return Pose2(float(p.x()), float(p.y()), float(wrap_angle(p.theta())))


# ----------------------------------------------------------------------------------------- registration
class Registrar(Protocol):
    def set_target(self, map_xy: np.ndarray) -> None: ...
    def align(self, src_xy: np.ndarray, init: Pose2) -> Pose2: ...


class SmallGicpRegistrar:
    """small_gicp GICP on 2D points extruded into vertical columns (or point-to-point ICP on z = 0)."""

    def __init__(self, cfg: SlamConfig, kind: Literal["GICP", "ICP"] = "GICP") -> None:
        self.cfg, self.kind = cfg, kind
        self._target = self._tree = None

    def _cloud(self, xy: np.ndarray):
        hs = self.cfg.extrude_heights if self.kind == "GICP" else (0.0,)
        pts = np.concatenate([np.column_stack((xy, np.full(len(xy), h))) for h in hs])
        cloud = small_gicp.PointCloud(pts)
        tree = small_gicp.KdTree(cloud)
        if self.kind == "GICP":
            small_gicp.estimate_covariances(cloud, tree, num_neighbors=self.cfg.gicp_neighbours)
        return cloud, tree

    def set_target(self, map_xy: np.ndarray) -> None:
        self._target, self._tree = self._cloud(map_xy)

    def align(self, src_xy: np.ndarray, init: Pose2) -> Pose2:
        src, _ = self._cloud(src_xy)
        res = small_gicp.align(
            self._target,
            src,
            self._tree,
            init_T_target_source=pose_to_matrix(init),
            registration_type=self.kind,
            max_correspondence_distance=self.cfg.max_correspondence,
            max_iterations=self.cfg.max_iterations,
        )
        return matrix_to_pose(np.asarray(res.T_target_source))


class KissIcpRegistrar:
    """KISS-ICP's registration (robust point-to-point ICP against its voxel hash map) on z = 0 points."""

    def __init__(self, cfg: SlamConfig) -> None:
        from kiss_icp.mapping import VoxelHashMap
        from kiss_icp.registration import Registration

        self.cfg = cfg
        self._map_cls = VoxelHashMap
        self._reg = Registration(
            max_num_iterations=cfg.max_iterations, convergence_criterion=1e-4, max_num_threads=1
        )
        self._map = None

    def set_target(self, map_xy: np.ndarray) -> None:
        self._map = self._map_cls(voxel_size=2 * self.cfg.voxel, max_distance=1e4, max_points_per_voxel=20)
        self._map.add_points(np.column_stack((map_xy, np.zeros(len(map_xy)))))

    def align(self, src_xy: np.ndarray, init: Pose2) -> Pose2:
        t = self._reg.align_points_to_map(
            np.column_stack((src_xy, np.zeros(len(src_xy)))),
            self._map,
            pose_to_matrix(init),
            self.cfg.max_correspondence,
            self.cfg.kiss_kernel,
        )
        return matrix_to_pose(np.asarray(t))


def make_registrar(cfg: SlamConfig) -> Registrar:
    if cfg.backend == "kiss_icp":
        return KissIcpRegistrar(cfg)
    return SmallGicpRegistrar(cfg, "GICP" if cfg.backend == "small_gicp" else "ICP")


def fitness(tree: cKDTree, pts_map: np.ndarray, inlier_dist: float) -> tuple[float, float]:
    """(share of points within ``inlier_dist`` [m] of the target, RMS distance of those [m])."""
    d, _ = tree.query(pts_map, distance_upper_bound=inlier_dist)
    ok = np.isfinite(d)
    return float(ok.mean()) if len(d) else 0.0, float(np.sqrt(np.mean(d[ok] ** 2))) if ok.any() else np.inf


# ---------------------------------------------------------------------------------------------- SLAM
@dataclass(frozen=True)
class Keyframe:
    """A keyframe: time [s], its downsampled scan (N, 2) in ``base_link``, path length at creation [m]."""

    index: int
    stamp: float
    points: np.ndarray = field(repr=False)
    travelled: float


@dataclass(frozen=True)
class LoopClosure:
    older: int
    newer: int
    relative: Pose2
    fitness: float
    rmse: float


@dataclass(frozen=True)
class SlamStep:
    """What one update did: the pose, whether the scan was degenerate / registered / made a keyframe."""

    pose: Pose2
    degenerate: bool
    registered: bool
    keyframe: bool
    loop_closed: bool
    information: float


class LidarSlam:
    """Scan-to-map 2D LiDAR SLAM with an iSAM2 pose graph (see the module docstring)."""

    def __init__(self, config: SlamConfig | None = None, initial_pose: Pose2 | None = None) -> None:
        self.config = config or SlamConfig()
        self._reg = make_registrar(self.config)
        self._initial = initial_pose
        self._pose: Pose2 | None = None
        self._odom_prev: Pose2 | None = None
        self._keyframes: list[Keyframe] = []
        self._kf_poses: list[Pose2] = []  # optimised map poses of the keyframes
        self._since_kf_degenerate = False
        self._travelled = 0.0
        self._isam = gtsam.ISAM2()
        self._local_tree: cKDTree | None = None
        self._local_start = 0  # first keyframe the local map may use
        self.loop_closures: list[LoopClosure] = []
        self.degenerate_count = 0
        self.rejected_count = 0

    # ------------------------------------------------------------------------------ outputs
    def pose(self) -> Pose2:
        """Current ``base_link`` pose in ``map``."""
        if self._pose is None:
            raise RuntimeError("no scan processed yet")
        return self._pose

    def keyframe_trajectory(self) -> list[tuple[float, Pose2]]:
        """(stamp [s], optimised map pose) of every keyframe (all re-read from the graph)."""
        self._refresh_all()
        return [(kf.stamp, p) for kf, p in zip(self._keyframes, self._kf_poses)]

    @property
    def keyframes(self) -> tuple[Keyframe, ...]:
        return tuple(self._keyframes)

    def map_points(self) -> np.ndarray:
        """All keyframe scans in ``map`` at their optimised poses, (N, 2) [m]."""
        if not self._keyframes:
            return np.zeros((0, 2))
        self._refresh_all()
        return self._points_in_map(range(len(self._keyframes)))

    def _refresh_all(self) -> None:
        if self._keyframes:
            est = self._isam.calculateEstimate()
            self._kf_poses = [_from_gtsam(est.atPose2(i)) for i in range(len(self._keyframes))]

    # ------------------------------------------------------------------------------ the step
    def update_scan(self, scan, odom: Pose2) -> SlamStep:
        """:meth:`update` from a LaserScan-like object (``ranges``, ``angle_*``, ``range_*``, ``mount``,
        ``stamp``)."""
        return self.update(scan_points_of(scan), odom, float(scan.stamp))

    def update(self, points_base: np.ndarray, odom: Pose2, stamp: float) -> SlamStep:
        """One scan: (N, 2) points [m] in ``base_link`` and the odometry/EKF pose at the scan's time."""
        c = self.config
        pts = voxel_downsample(np.asarray(points_base, dtype=float).reshape(-1, 2), c.voxel)
        if self._pose is None:
            predicted = self._initial if self._initial is not None else odom
        else:
            predicted = self._pose.compose(self._odom_prev.inverse().compose(odom))
        self._odom_prev = odom
        info, _ = scan_information(pts, c.normal_neighbours, c.info_length)
        degenerate = len(pts) < c.min_points or info < c.min_information
        registered = False
        if degenerate:
            self.degenerate_count += 1
            pose = predicted
        elif not self._keyframes:
            pose = predicted
        else:
            pose, registered = self._register(voxel_downsample(pts, c.source_voxel), predicted)
        if self._pose is not None:
            self._travelled += float(np.hypot(pose.x - self._pose.x, pose.y - self._pose.y))
        self._pose = pose
        self._since_kf_degenerate |= degenerate or not registered
        make_kf = not degenerate and (not self._keyframes or self._far_from_last_keyframe(pose))
        loop = False
        if make_kf:
            loop = self._add_keyframe(pts, pose, stamp)
        return SlamStep(self._pose, degenerate, registered, make_kf, loop, info)

    def _register(self, pts: np.ndarray, predicted: Pose2) -> tuple[Pose2, bool]:
        c = self.config
        est = self._reg.align(pts, predicted)
        d = predicted.inverse().compose(est)
        fit, _ = fitness(self._local_tree, est.transform_points(pts), c.inlier_dist)
        too_far = np.hypot(d.x, d.y) > c.max_correction[0] or abs(d.yaw) > c.max_correction[1]
        if too_far or fit < c.min_fitness:
            self.rejected_count += 1
            return predicted, False
        return est, True

    def _far_from_last_keyframe(self, pose: Pose2) -> bool:
        d = self._kf_poses[-1].inverse().compose(pose)
        return np.hypot(d.x, d.y) >= self.config.keyframe_distance or abs(d.yaw) >= self.config.keyframe_yaw

    # ------------------------------------------------------------------------------ back end
    def _add_keyframe(self, pts: np.ndarray, pose: Pose2, stamp: float) -> bool:
        c = self.config
        k = len(self._keyframes)
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        values.insert(k, _to_gtsam(pose))
        if k == 0:
            prior = gtsam.noiseModel.Diagonal.Sigmas(np.full(3, 1e-3))
            graph.add(gtsam.PriorFactorPose2(0, _to_gtsam(pose), prior))
        else:
            rel = self._kf_poses[-1].inverse().compose(pose)
            if self._since_kf_degenerate:
                dist = max(float(np.hypot(rel.x, rel.y)), 0.1)
                sig = np.array(c.odom_sigma_per_m) * dist
            else:
                sig = np.array(c.scan_sigma)
            noise = gtsam.noiseModel.Diagonal.Sigmas(sig)
            graph.add(gtsam.BetweenFactorPose2(k - 1, k, _to_gtsam(rel), noise))
            if self._since_kf_degenerate and rel_dist_exceeds(rel, c.keyframe_distance * 2):
                self._local_start = k  # after a long blind stretch the old keyframes disagree: start afresh
        self._keyframes.append(Keyframe(k, stamp, pts, self._travelled))
        self._kf_poses.append(pose)
        self._since_kf_degenerate = False
        loop = self._find_loop(k, pts, pose)
        if loop is not None:
            huber = gtsam.noiseModel.mEstimator.Huber.Create(1.345)
            base = gtsam.noiseModel.Diagonal.Sigmas(np.array(c.loop_sigma))
            noise = gtsam.noiseModel.Robust.Create(huber, base)
            graph.add(gtsam.BetweenFactorPose2(loop.older, loop.newer, _to_gtsam(loop.relative), noise))
            self.loop_closures.append(loop)
        self._isam.update(graph, values)
        if loop is not None:
            for _ in range(3):
                self._isam.update()
        # After a loop closure every pose may move; otherwise only the recent ones do (read those: flat cost).
        first = 0 if loop is not None else max(0, k - c.local_map_keyframes)
        for i in range(first, k + 1):
            self._kf_poses[i] = _from_gtsam(self._isam.calculateEstimatePose2(i))
        self._pose = self._kf_poses[-1]  # the newest keyframe *is* the current scan
        self._rebuild_local_map()
        return loop is not None

    def _points_in_map(self, indices) -> np.ndarray:
        kfs, poses = self._keyframes, self._kf_poses
        return np.concatenate([poses[i].transform_points(kfs[i].points) for i in indices])

    def _rebuild_local_map(self) -> None:
        c = self.config
        n = len(self._keyframes)
        first = max(self._local_start, n - c.local_map_keyframes)
        local = voxel_downsample(self._points_in_map(range(first, n)), c.voxel)
        self._reg.set_target(local)
        self._local_tree = cKDTree(local)

    def _find_loop(self, k: int, pts: np.ndarray, pose: Pose2) -> LoopClosure | None:
        c = self.config
        if self.loop_closures and k - self.loop_closures[-1].newer < c.loop_every:
            return None
        travelled = self._keyframes[k].travelled
        cands = [
            j
            for j in range(k)
            if travelled - self._keyframes[j].travelled >= c.loop_min_travel
            and np.hypot(self._kf_poses[j].x - pose.x, self._kf_poses[j].y - pose.y) <= c.loop_radius
        ]
        if not cands:
            return None
        j = min(cands, key=lambda i: np.hypot(self._kf_poses[i].x - pose.x, self._kf_poses[i].y - pose.y))
        lo, hi = max(0, j - c.loop_submap), min(k, j + c.loop_submap + 1)
        recent = (i for i in range(j, k) if travelled - self._keyframes[i].travelled < c.loop_min_travel)
        hi = min(hi, next(recent, k))  # the submap holds old keyframes only
        sub = voxel_downsample(self._points_in_map(range(lo, hi)), c.voxel)
        reg = make_registrar(c)
        reg.set_target(sub)
        est = reg.align(pts, pose)
        d = pose.inverse().compose(est)
        if np.hypot(d.x, d.y) > c.loop_max_correction[0] or abs(d.yaw) > c.loop_max_correction[1]:
            return None
        fit, rmse = fitness(cKDTree(sub), est.transform_points(pts), c.inlier_dist)
        if fit < c.loop_min_fitness or rmse > c.loop_max_rmse:
            return None
        return LoopClosure(j, k, self._kf_poses[j].inverse().compose(est), fit, rmse)
