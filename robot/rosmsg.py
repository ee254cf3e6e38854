"""HAL messages <-> ROS messages (rosbags' pure-Python types, no ROS install), as inverse pairs.

Used by the replay backend (log → :class:`robot.hal.SensorFrame`) and by ``spr record``
(sim → log). Supported: ``sensor_msgs/Image`` (rgb8, bgr8, mono8; 32FC1 [m] and 16UC1 [mm] depth),
``CompressedImage`` (jpeg/png via OpenCV), ``CameraInfo`` (plumb_bob), ``LaserScan``, ``Imu`` (with its
orientation and covariances), ``NavSatFix`` (with its covariance), ``nav_msgs/Odometry`` (its twist, in
the child or the parent frame, its pose and twist variances), ``tf2_msgs/TFMessage`` (static sensor
mounts) and
``sensor_msgs/JointState`` for the drive motor and steering encoders (joint names ``drive_motor``:
position [rad of the motor shaft], velocity [rad/s]; ``steering``: position [rad]), which have no
dedicated ROS message.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

from perception.geometry import CameraIntrinsics, Mount
from robot.hal import (
    CameraImage,
    DriveEncoder,
    GnssFix,
    ImuReading,
    LaserScan,
    OdometryTwist,
    SteeringEncoder,
)

SUPPORTED_TYPES = {
    "sensor_msgs/msg/Image",
    "sensor_msgs/msg/CompressedImage",
    "sensor_msgs/msg/CameraInfo",
    "sensor_msgs/msg/LaserScan",
    "sensor_msgs/msg/Imu",
    "sensor_msgs/msg/NavSatFix",
    "nav_msgs/msg/Odometry",
    "tf2_msgs/msg/TFMessage",
    "sensor_msgs/msg/JointState",
}


def typestore_for(ros1: bool):
    """rosbags typestore for ROS1 (noetic) or ROS2 (humble) logs; ROS1's lacks tf2_msgs, registered here."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if "tf2_msgs/msg/TFMessage" not in ts.types:
        ts.register(
            get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage")
        )
    return ts


def stamp_of(msg) -> float:
    s = msg.header.stamp
    return s.sec + s.nanosec * 1e-9


class _Maker:
    """Builds messages of either typestore: ROS1 spells some fields in capitals (CameraInfo K, D, ...)
    and has ``Header.seq``; fields are matched case-insensitively and missing ``seq`` filled with 0."""

    def __init__(self, typestore) -> None:
        self.types = typestore.types

    def __getitem__(self, name: str):
        cls = self.types[name]
        fields = {f.name.lower(): f.name for f in dataclasses.fields(cls)}

        def make(**kw):
            args = {fields[k.lower()]: v for k, v in kw.items()}
            if "seq" in fields and "seq" not in args:
                args["seq"] = 0
            return cls(**args)

        return make


def _get(msg, name: str):
    """Field ``name`` of a ROS1 or ROS2 message (ROS1 capitalises some)."""
    return getattr(msg, name) if hasattr(msg, name) else getattr(msg, name.upper())


def _types(typestore):
    return _Maker(typestore)


def _header(T, stamp: float, frame: str):
    sec = int(math.floor(stamp))
    return T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=int(round((stamp - sec) * 1e9))),
        frame_id=frame,
    )


# ------------------------------------------------------------------------------------------ images
def image_from_msg(msg) -> tuple[np.ndarray, str]:
    """sensor_msgs/Image -> (array, kind) with kind 'rgb' (H×W×3 uint8) or 'depth' (H×W float32 [m])."""
    h, w, enc = int(msg.height), int(msg.width), str(msg.encoding).lower()
    buf = np.asarray(msg.data, dtype=np.uint8)
    if enc in ("rgb8", "bgr8"):
        img = buf.reshape(h, int(msg.step))[:, : w * 3].reshape(h, w, 3)
        return (img.copy() if enc == "rgb8" else img[:, :, ::-1].copy()), "rgb"
    if enc in ("mono8", "8uc1"):
        img = buf.reshape(h, int(msg.step))[:, :w]
        return np.repeat(img[:, :, None], 3, axis=2), "rgb"
    if enc == "32fc1":
        d = buf.reshape(h, int(msg.step))[:, : w * 4].copy().view("<f4" if not msg.is_bigendian else ">f4")
        return d.reshape(h, w).astype(np.float32), "depth"
    if enc in ("16uc1", "mono16"):
        d = buf.reshape(h, int(msg.step))[:, : w * 2].copy().view("<u2" if not msg.is_bigendian else ">u2")
        return d.reshape(h, w).astype(np.float32) / 1000.0, "depth"
    raise ValueError(f"unsupported image encoding {msg.encoding!r}")


def image_to_msg(typestore, stamp: float, frame: str, img: np.ndarray):
    T = _types(typestore)
    if img.ndim == 3:
        h, w = img.shape[:2]
        return T["sensor_msgs/msg/Image"](
            header=_header(T, stamp, frame),
            height=h,
            width=w,
            encoding="rgb8",
            is_bigendian=0,
            step=w * 3,
            data=np.ascontiguousarray(img, dtype=np.uint8).reshape(-1),
        )
    h, w = img.shape
    return T["sensor_msgs/msg/Image"](
        header=_header(T, stamp, frame),
        height=h,
        width=w,
        encoding="32FC1",
        is_bigendian=0,
        step=w * 4,
        data=np.ascontiguousarray(img, dtype="<f4").view(np.uint8).reshape(-1),
    )


def compressed_from_msg(msg) -> np.ndarray:
    arr = cv2.imdecode(np.asarray(msg.data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if arr is None:
        raise ValueError(f"CompressedImage ({msg.format}) could not be decoded")
    return cv2.cvtColor(arr, cv2.COLOR_BGR2RGB)


def intrinsics_from_msg(msg) -> CameraIntrinsics:
    k = list(_get(msg, "k"))
    d = list(_get(msg, "d")) + [0.0] * 5
    return CameraIntrinsics(
        int(msg.width), int(msg.height), k[0], k[4], k[2], k[5], tuple(float(x) for x in d[:5])
    )


def intrinsics_to_msg(typestore, stamp: float, frame: str, intr: CameraIntrinsics):
    T = _types(typestore)
    k = np.array([intr.fx, 0, intr.cx, 0, intr.fy, intr.cy, 0, 0, 1], dtype=np.float64)
    p = np.array([intr.fx, 0, intr.cx, 0, 0, intr.fy, intr.cy, 0, 0, 0, 1, 0], dtype=np.float64)
    return T["sensor_msgs/msg/CameraInfo"](
        header=_header(T, stamp, frame),
        height=intr.height,
        width=intr.width,
        distortion_model="plumb_bob",
        d=np.array(intr.dist, dtype=np.float64),
        k=k,
        r=np.eye(3).reshape(-1),
        p=p,
        binning_x=0,
        binning_y=0,
        roi=T["sensor_msgs/msg/RegionOfInterest"](
            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
        ),
    )


def camera_image(
    name: str, stamp: float, rgb: np.ndarray, intr: CameraIntrinsics, mount: Mount, depth=None
) -> CameraImage:
    if (rgb.shape[1], rgb.shape[0]) != (intr.width, intr.height):
        intr = intr.scaled(rgb.shape[1], rgb.shape[0])
    return CameraImage(stamp=stamp, name=name, image=rgb, intrinsics=intr, extrinsics=mount, depth=depth)


# ------------------------------------------------------------------------------------------ scans
def scan_from_msg(msg, frame: str, mount: Mount) -> LaserScan:
    r = np.asarray(msg.ranges, dtype=np.float32).copy()
    r[~np.isfinite(r) | (r < msg.range_min) | (r > msg.range_max)] = np.nan
    inten = np.asarray(msg.intensities, dtype=np.float32)
    return LaserScan(
        stamp=stamp_of(msg),
        frame=frame,
        angle_min=float(msg.angle_min),
        angle_increment=float(msg.angle_increment),
        ranges=r,
        range_min=float(msg.range_min),
        range_max=float(msg.range_max),
        mount=mount,
        intensities=inten.copy() if len(inten) == len(r) else None,
    )


def scan_to_msg(typestore, scan: LaserScan):
    T = _types(typestore)
    n = len(scan.ranges)
    r = np.where(np.isfinite(scan.ranges), scan.ranges, np.inf).astype(np.float32)
    return T["sensor_msgs/msg/LaserScan"](
        header=_header(T, scan.stamp, scan.frame),
        angle_min=scan.angle_min,
        angle_max=scan.angle_min + scan.angle_increment * (n - 1),
        angle_increment=scan.angle_increment,
        time_increment=0.0,
        scan_time=0.0,
        range_min=scan.range_min,
        range_max=scan.range_max,
        ranges=r,
        intensities=(
            np.zeros(0, np.float32) if scan.intensities is None else scan.intensities.astype(np.float32)
        ),
    )


# ------------------------------------------------------------------------------------------ imu, gnss, odom
def _covariance(values) -> tuple[float, ...] | None:
    """A ROS covariance array, or None where it says "unknown" (all zeros, or -1 in its first element:
    REP-145's "not provided")."""
    c = tuple(float(x) for x in values)
    if not c or c[0] == -1.0 or not any(c):
        return None
    return c


def _yaw_of(q) -> float:
    return math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y**2 + q.z**2))


def imu_from_msg(msg, mount: Mount) -> ImuReading:
    """sensor_msgs/Imu -> ImuReading; the orientation is kept unless REP-145 marks it as not provided
    (orientation_covariance[0] = -1) or it is not a unit quaternion."""
    w, a, q = msg.angular_velocity, msg.linear_acceleration, msg.orientation
    quat = (float(q.x), float(q.y), float(q.z), float(q.w))
    ocov = tuple(float(x) for x in msg.orientation_covariance)
    has_orientation = (not ocov or ocov[0] != -1.0) and abs(math.fsum(x * x for x in quat) - 1.0) < 1e-3
    return ImuReading(
        stamp=stamp_of(msg),
        gyro=(w.x, w.y, w.z),
        accel=(a.x, a.y, a.z),
        mount=mount,
        orientation=quat if has_orientation else None,
        orientation_cov=_covariance(ocov) if has_orientation else None,
        gyro_cov=_covariance(msg.angular_velocity_covariance),
        accel_cov=_covariance(msg.linear_acceleration_covariance),
    )


def imu_to_msg(typestore, imu: ImuReading, frame: str = "imu"):
    T = _types(typestore)
    V, Q = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]

    def cov(c):
        return np.zeros(9) if c is None else np.asarray(c, dtype=float)

    if imu.orientation is None:
        quat, ocov = (0.0, 0.0, 0.0, 1.0), np.zeros(9)
        ocov[0] = -1.0  # orientation not provided (REP-145)
    else:
        quat, ocov = imu.orientation, cov(imu.orientation_cov)
    return T["sensor_msgs/msg/Imu"](
        header=_header(T, imu.stamp, frame),
        orientation=Q(x=quat[0], y=quat[1], z=quat[2], w=quat[3]),
        orientation_covariance=ocov,
        angular_velocity=V(x=imu.gyro[0], y=imu.gyro[1], z=imu.gyro[2]),
        angular_velocity_covariance=cov(imu.gyro_cov),
        linear_acceleration=V(x=imu.accel[0], y=imu.accel[1], z=imu.accel[2]),
        linear_acceleration_covariance=cov(imu.accel_cov),
    )


UNKNOWN_GNSS_STD = 2.5  # [m] 1σ of a fix whose message gives no covariance (a plain GPS, HDOP ~1)


def gnss_from_msg(msg) -> GnssFix | None:
    """sensor_msgs/NavSatFix -> GnssFix (None for STATUS_NO_FIX); the horizontal covariance is kept when
    the message has one (position_covariance_type > 0)."""
    if int(msg.status.status) < 0:
        return None  # STATUS_NO_FIX
    c = np.asarray(msg.position_covariance, dtype=float)
    known = int(msg.position_covariance_type) > 0 and c[0] > 0.0 and c[4] > 0.0
    std = math.sqrt(max(0.5 * (c[0] + c[4]), 1e-6)) if known else UNKNOWN_GNSS_STD
    return GnssFix(
        stamp=stamp_of(msg),
        lat=float(msg.latitude),
        lon=float(msg.longitude),
        alt=float(msg.altitude),
        std_m=std,
        quality=int(msg.status.status) + 1,
        covariance=(float(c[0]), float(c[1]), float(c[3]), float(c[4])) if known else None,
    )


def gnss_to_msg(typestore, fix: GnssFix, frame: str = "gnss"):
    T = _types(typestore)
    cov = np.diag([fix.std_m**2, fix.std_m**2, (2 * fix.std_m) ** 2])
    if fix.covariance is not None:
        cov[:2, :2] = np.reshape(fix.covariance, (2, 2))
    return T["sensor_msgs/msg/NavSatFix"](
        header=_header(T, fix.stamp, frame),
        status=T["sensor_msgs/msg/NavSatStatus"](status=fix.quality - 1, service=1),
        latitude=fix.lat,
        longitude=fix.lon,
        altitude=fix.alt,
        position_covariance=cov.reshape(-1),
        position_covariance_type=2,
    )


def odom_from_msg(msg, twist_frame: str = "child") -> OdometryTwist:
    """nav_msgs/Odometry -> OdometryTwist. The twist is in the child frame (``base_link``) as REP-105 and
    the message definition say, or, with ``twist_frame = "parent"``, in the odometry's own world frame
    (as some drivers publish it): it is then turned into the child frame by the message's own yaw."""
    tw, p = msg.twist.twist, msg.pose.pose
    yaw = _yaw_of(p.orientation)
    vx, vy = float(tw.linear.x), float(tw.linear.y)
    if twist_frame == "parent":
        c, s = math.cos(yaw), math.sin(yaw)
        vx, vy = c * vx + s * vy, -s * vx + c * vy
    cov = np.asarray(msg.twist.covariance, dtype=float)
    return OdometryTwist(
        stamp=stamp_of(msg),
        v=vx,
        yaw_rate=float(tw.angular.z),
        lateral=vy,
        pose=(float(p.position.x), float(p.position.y), yaw),
        v_var=float(cov[0]) if cov[0] > 0.0 else None,
        yaw_rate_var=float(cov[35]) if cov[35] > 0.0 else None,
    )


def joints_from_msg(
    msg, counts_per_rev: int, gear_ratio: float
) -> tuple[DriveEncoder | None, SteeringEncoder | None]:
    names = list(msg.name)
    t = stamp_of(msg)
    drive = steer = None
    if "drive_motor" in names:
        i = names.index("drive_motor")
        counts = int(round(msg.position[i] / (2 * math.pi) * counts_per_rev))
        rpm = float(msg.velocity[i]) * 60.0 / (2 * math.pi) if len(msg.velocity) > i else 0.0
        drive = DriveEncoder(
            stamp=t, position_counts=counts, rpm=rpm, counts_per_rev=counts_per_rev, gear_ratio=gear_ratio
        )
    if "steering" in names:
        steer = SteeringEncoder(stamp=t, angle=float(msg.position[names.index("steering")]))
    return drive, steer


def joints_to_msg(typestore, stamp: float, drive: DriveEncoder | None, steer: SteeringEncoder | None):
    T = _types(typestore)
    names, pos, vel = [], [], []
    if drive is not None:
        names.append("drive_motor")
        pos.append(drive.position_counts * 2 * math.pi / drive.counts_per_rev)
        vel.append(drive.rpm * 2 * math.pi / 60.0)
    if steer is not None:
        names.append("steering")
        pos.append(steer.angle)
        vel.append(0.0)
    return T["sensor_msgs/msg/JointState"](
        header=_header(T, stamp, "base_link"),
        name=names,
        position=np.array(pos, float),
        velocity=np.array(vel, float),
        effort=np.zeros(0, float),
    )


def mounts_from_tf(msg, base_frame: str = "base_link") -> dict[str, Mount]:
    """Static transforms base_link -> sensor frames as mounts (direct children only)."""
    out = {}
    for tr in msg.transforms:
        if tr.header.frame_id.lstrip("/") != base_frame:
            continue
        t, q = tr.transform.translation, tr.transform.rotation
        # quaternion -> roll, pitch, yaw (ZYX)
        roll = math.atan2(2 * (q.w * q.x + q.y * q.z), 1 - 2 * (q.x**2 + q.y**2))
        pitch = math.asin(max(-1.0, min(1.0, 2 * (q.w * q.y - q.z * q.x))))
        yaw = math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y**2 + q.z**2))
        out[tr.child_frame_id.lstrip("/")] = Mount(t.x, t.y, t.z, roll, pitch, yaw)
    return out


def mounts_to_tf(typestore, stamp: float, mounts: dict[str, Mount], base_frame: str = "base_link"):
    T = _types(typestore)
    trs = []
    for child, m in mounts.items():
        cr, sr = math.cos(m.roll / 2), math.sin(m.roll / 2)
        cp, sp = math.cos(m.pitch / 2), math.sin(m.pitch / 2)
        cy, sy = math.cos(m.yaw / 2), math.sin(m.yaw / 2)
        q = T["geometry_msgs/msg/Quaternion"](
            x=sr * cp * cy - cr * sp * sy,
            y=cr * sp * cy + sr * cp * sy,
            z=cr * cp * sy - sr * sp * cy,
            w=cr * cp * cy + sr * sp * sy,
        )
        trs.append(
            T["geometry_msgs/msg/TransformStamped"](
                header=_header(T, stamp, base_frame),
                child_frame_id=child,
                transform=T["geometry_msgs/msg/Transform"](
                    translation=T["geometry_msgs/msg/Vector3"](x=m.x, y=m.y, z=m.z), rotation=q
                ),
            )
        )
    return T["tf2_msgs/msg/TFMessage"](transforms=trs)
