"""Dead-reckoning EKF on the rear-axle bicycle model, with gated GNSS fixes and an optional absolute yaw.

State vector (5,):  ``[x [m], y [m], yaw [rad], v [m/s], b [rad/s]]`` in the local ENU ``map``/``odom`` frame
(x east, y north, yaw counter-clockwise from east); ``(x, y, yaw)`` is the pose of ``base_link`` (the
rear-axle centre), ``v`` its forward speed and ``b`` the additive bias of the IMU yaw rate.

Process model (the same kinematic bicycle on the rear axle as ``robot/kinematics.py``; re-implemented here
because ``mapping`` may not import ``robot``; ``robot.kinematics.step`` integrates the exact arc, this filter
the midpoint-heading discretisation, which differs by O(v dt (w dt)²) per step).  With the yaw rate ``w``
over the step ``dt`` and the midpoint heading ``m = yaw + w dt / 2``::

    x'   = x + v cos(m) dt
    y'   = y + v sin(m) dt
    yaw' = yaw + w dt
    v'   = v                    (random walk, accel noise)
    b'   = b                    (random walk)

where ``w = g - b`` with ``g`` the measured IMU yaw rate (gyro mode, the IMU as the control input as in
strapdown dead reckoning), or ``w = v tan(delta) / L`` from the steering angle ``delta`` and wheelbase
``L`` (kinematic mode), or the odometry's own yaw rate (twist mode); ``b`` is frozen without the gyro.

Jacobian ``F = df/dstate`` (gyro mode; ``s = sin(m)``, ``c = cos(m)``, and ``dm/db = -dt/2``)::

    dx'/dyaw = -v s dt        dx'/dv = c dt        dx'/db = -v s dt * (-dt/2) =  v s dt²/2
    dy'/dyaw =  v c dt        dy'/dv = s dt        dy'/db =  v c dt * (-dt/2) = -v c dt²/2
    dyaw'/db = -dt

all other off-diagonal terms are 0 and the diagonal is 1.  In kinematic mode ``w`` depends on ``v``
instead: ``dyaw'/dv = tan(delta) dt / L``, ``dx'/dv = c dt - v s dt²/2 * tan(delta)/L``,
``dy'/dv = s dt + v c dt²/2 * tan(delta)/L`` and the ``b`` column is zero.

Odometry models, with slip.  Wheel odometry reports ``k_v v`` and (twist) ``k_w w`` with the calibrated
scales ``k_v = odom_speed_scale`` and ``k_w = odom_turn_scale``, and errs with 1σ

    σ_v² = wheel_speed_std² + (speed_slip v)²
    σ_w² = σ_w0² + (turn_slip w)²

(the velocity motion model's noise that grows with the motion, Thrun et al., *Probabilistic Robotics*
§5.3).  The odometry kind (``ODOMETRY_KINDS``) gives what the config leaves open.  ``"ackermann"``:
``w = v tan(delta) / L`` with ``σ_w0 = kinematic_yaw_rate_std`` plus the steering noise through
``v / (L cos² delta)``; the tyres slip little (``turn_slip`` 0.05, ``position_walk`` 0.02 m/√s), and the
odometry's yaw rate when it reads straight is a reference for the gyro bias.  ``"skid_steer"``: the
wheels slide sideways in every turn, so the yaw rate the wheels give is off by a share of itself that
changes with the ground (the effective track is wider than the wheels' and not constant, Mandow et al.
2007: ``turn_slip`` 0.3, ``σ_w0 = twist_yaw_rate_std``), the robot slides sideways (``position_walk``
0.1 m/√s), and its odometry is no reference for the gyro bias even when it reads straight (a wheel
radius 0.1 % off makes it curve by more than a good gyro's bias).

Measurements:

* odometry speed ``z = v_odo / k_v``: ``H = [0, 0, 0, 1, 0]``, ``R = (σ_v / k_v)²``.
* gyro bias, observed only where it is observable, from the gyro averaged over an odometry interval
  ``ḡ`` against a yaw-rate reference ``w_ref``: ``z = ḡ - w_ref``, ``h = b``, ``H = [0, 0, 0, 0, 1]``.
  The references: *standstill* (odometry speed below ``still_speed`` and its yaw rate below
  ``still_yaw_rate`` for ``still_time``: ``w_ref = 0``, a zero-angular-rate update) and *straight
  driving* (at least ``bias_min_speed``, steering within ``bias_max_steering`` or the odometry's and the
  gyro's yaw rates within ``straight_yaw_rate``: ``w_ref`` the odometry's, with its slip noise and its
  systematic error ``straight_yaw_rate_std``; used only while the bias is less certain than that error,
  and only where the odometry kind allows).  The bias starts at ``gyro_bias0`` (a calibration at rest).
  The update is bounded:
  gated at ``bias_gate_chi2`` (1 dof), the step clipped to ``bias_max_step`` and the bias to
  ``gyro_bias_max``, and its gain is restricted to ``b`` (a Schmidt, or "consider", update: the pose
  and speed are not moved by a bias observation, whose reference may be wrong in ways the model does
  not know; Joseph form keeps ``P`` consistent with that gain).
* absolute yaw (optional, ``imu_yaw``) from the IMU's orientation: ``z = yaw_imu + offset``,
  ``H = [0, 0, 1, 0, 0]``, with the IMU's own variance (or ``imu_yaw_std``), gated at ``yaw_gate_chi2``.
* GNSS fix of the antenna at lever arm ``(ax, ay)`` in ``base_link``::

      h = [x + ax cos(yaw) - ay sin(yaw),  y + ax sin(yaw) + ay cos(yaw)]
      H = [[1, 0, -ax sin(yaw) - ay cos(yaw), 0, 0],
           [0, 1,  ax cos(yaw) - ay sin(yaw), 0, 0]]

  with the receiver's covariance (NavSatFix) times ``gnss_std_scale²``, gated by the squared Mahalanobis
  distance ``d² = r^T S^-1 r`` against ``gate_chi2`` (chi-square 99.9 %, 2 dof = 13.82).  A multipath jump
  or a fix during an outage's recovery is rejected; but fixes rejected for ``gnss_recover_s`` in a row
  (at least ``gnss_recover_fixes``) mean the estimate has left them, not that they all are wrong: the
  next one is re-acquired by widening the position covariance along its innovation (``P += r r^T``,
  after which ``d² < 1``) and fusing it.  The alarm is raised while the fraction of rejected fixes among
  the last ``alarm_window`` reaches ``alarm_fraction``.  The absolute yaw is re-acquired the same way.

Missing inputs (outages) are simply absent: the filter then predicts only, with the speed held by the
random-walk model and the covariance growing (with no yaw-rate input at all the yaw variance grows as
``(no_yaw_rate_std * T)²`` over the coasting time ``T``: the unknown turn rate persists).

:class:`SensorFusion` feeds the filter time-stamped readings in their order (IMU, wheel speed,
steering, odometry twist, GNSS): it predicts to each reading's stamp with the freshest yaw-rate source
and applies the reading.  The state and covariance live in a filterpy ``ExtendedKalmanFilter``, whose
``update`` fuses the GNSS fixes; the scalar observations use the Joseph-form update written out in
closed form (they run at the odometry rate).
"""

from __future__ import annotations

import math
from collections import Counter, deque
from dataclasses import dataclass
from typing import Literal

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from pydantic import BaseModel, ConfigDict, Field

from perception.geometry import Mount, Pose2, wrap_angle

CHI2_2DOF_999 = 13.815510557964274  # chi-square 99.9 % quantile, 2 degrees of freedom
CHI2_1DOF_999 = 10.827566170662733  # 99.9 %, 1 degree of freedom
CHI2_1DOF_99 = 6.6348966010212145  # 99 %, 1 degree of freedom


@dataclass(frozen=True)
class OdometryKind:
    """What an odometry kind implies where the config does not say otherwise (module doc)."""

    turn_slip: float  # odometry yaw-rate error per yaw rate
    position_walk: float  # [m/sqrt(s)] sideways slip and model error
    straight_bias: bool  # its yaw rate when it reads straight is a reference for the gyro bias


ODOMETRY_KINDS = {
    "ackermann": OdometryKind(turn_slip=0.05, position_walk=0.02, straight_bias=True),
    "skid_steer": OdometryKind(turn_slip=0.3, position_walk=0.1, straight_bias=False),
}

_X, _Y, _YAW, _V, _B = range(5)
_EYE5 = np.eye(5)
_EYE5.flags.writeable = False  # copied, never changed


class EkfConfig(BaseModel):
    """Noise model, odometry model, bias learning and gating of :class:`DeadReckoningEKF` (all 1σ)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    wheelbase: float = Field(0.85, gt=0.0, description="[m] rear to front axle")
    gnss_lever_arm: tuple[float, float] = Field((0.0, 0.0), description="[m] antenna x, y in base_link")
    # --- odometry
    odometry: Literal["ackermann", "skid_steer"] = Field(
        "ackermann", description="how the wheels steer: the odometry's slip model"
    )
    odom_speed_scale: float = Field(
        1.0, gt=0.5, lt=2.0, description="odometry speed per true speed (calibration, e.g. tyre radius)"
    )
    odom_turn_scale: float = Field(
        1.0, gt=0.2, lt=5.0, description="odometry yaw rate per true yaw rate (skid-steer calibration)"
    )
    wheel_speed_std: float = Field(0.05, gt=0.0, description="[m/s] wheel-speed measurement noise")
    speed_slip: float = Field(0.02, ge=0.0, le=1.0, description="odometry speed error per speed")
    steering_std: float = Field(0.01, ge=0.0, description="[rad] steering-angle measurement noise")
    kinematic_yaw_rate_std: float = Field(0.05, gt=0.0, description="[rad/s] bicycle-model mismatch (slip)")
    twist_yaw_rate_std: float = Field(0.05, gt=0.0, description="[rad/s] odometry yaw-rate noise (twist)")
    turn_slip: float | None = Field(
        None,
        ge=0.0,
        le=2.0,
        description="odometry yaw-rate error per yaw rate; none: the odometry kind's (0.05 Ackermann, "
        "0.3 skid-steer)",
    )
    # --- gyro and its bias
    gyro_std: float = Field(0.005, ge=0.0, description="[rad/s] yaw-rate noise per sample")
    gyro_bias_walk: float = Field(1e-4, ge=0.0, description="[rad/s/sqrt(s)] bias random walk")
    gyro_bias0: float = Field(0.0, description="[rad/s] the gyro's bias at the start (calibrated at rest)")
    gyro_bias_max: float = Field(0.1, gt=0.0, description="[rad/s] the bias estimate is held within this")
    still_speed: float = Field(
        0.01, ge=0.0, description="[m/s] odometry speed below which the robot is still"
    )
    still_yaw_rate: float = Field(0.01, ge=0.0, description="[rad/s] and its odometry yaw rate below this")
    still_time: float = Field(0.5, ge=0.0, description="[s] still this long before the gyro bias is read")
    bias_min_speed: float = Field(0.2, ge=0.0, description="[m/s] straight driving: at least this fast")
    bias_max_steering: float = Field(0.05, ge=0.0, description="[rad] straight driving: steering within this")
    straight_yaw_rate: float = Field(
        0.01, ge=0.0, description="[rad/s] straight driving (twist): odometry and gyro yaw rates within this"
    )
    bias_from_straight: bool | None = Field(
        None,
        description="learn the bias when driving straight; none: the odometry kind's (Ackermann yes, "
        "skid-steer no)",
    )
    straight_yaw_rate_std: float = Field(
        0.001,
        gt=0.0,
        description="[rad/s] the odometry's yaw rate when it reads straight (wheel radii, steering zero)",
    )
    bias_gate_chi2: float = Field(CHI2_1DOF_99, gt=0.0, description="gate on a bias observation's d²")
    bias_max_step: float = Field(0.002, gt=0.0, description="[rad/s] largest bias change per observation")
    # --- absolute yaw from the IMU's orientation
    imu_yaw: bool = Field(False, description="fuse the yaw of the IMU's orientation (north-referenced IMUs)")
    imu_yaw_offset_deg: float = Field(
        0.0, description="[deg] added to the IMU's yaw (its reference, e.g. magnetic declination)"
    )
    imu_yaw_std: float | None = Field(
        None, gt=0.0, description="[rad] yaw noise; none: the IMU's own orientation covariance"
    )
    yaw_gate_chi2: float = Field(CHI2_1DOF_999, gt=0.0, description="gate on an absolute yaw's d²")
    # --- process noise
    accel_std: float = Field(1.0, gt=0.0, description="[m/s²] speed random walk (unmodelled acceleration)")
    position_walk: float | None = Field(
        None,
        ge=0.0,
        description="[m/sqrt(s)] lateral slip / model error; none: the odometry kind's (0.02 Ackermann, "
        "0.1 skid-steer)",
    )
    yaw_walk: float = Field(0.005, ge=0.0, description="[rad/sqrt(s)] yaw model error")
    no_yaw_rate_std: float = Field(0.3, gt=0.0, description="[rad/s] yaw-rate uncertainty with no yaw input")
    input_timeout: float = Field(
        0.5, gt=0.0, description="[s] a yaw-rate source silent this long is no longer used to predict"
    )
    # --- initial state
    init_pos_std: float = Field(1.0, gt=0.0, description="[m]")
    init_yaw_std: float = Field(0.1, gt=0.0, description="[rad]")
    init_speed_std: float = Field(0.5, gt=0.0, description="[m/s]")
    init_bias_std: float = Field(0.02, gt=0.0, description="[rad/s]")
    # --- GNSS
    gnss_std_scale: float = Field(
        1.0, gt=0.0, description="multiplies the receiver's std (it under-reports time-correlated errors)"
    )
    gate_chi2: float = Field(CHI2_2DOF_999, gt=0.0, description="GNSS gate on d² (2 dof)")
    gnss_recover_s: float = Field(
        10.0, gt=0.0, description="[s] of fixes all rejected after which the next one is re-acquired"
    )
    gnss_recover_fixes: int = Field(5, ge=1, description="and at least this many rejected in a row")
    alarm_window: int = Field(20, ge=1, description="number of recent fixes watched by the alarm")
    alarm_fraction: float = Field(0.5, gt=0.0, le=1.0, description="rejected share that raises the alarm")

    @property
    def slip(self) -> float:
        """``turn_slip``, or the odometry kind's."""
        return ODOMETRY_KINDS[self.odometry].turn_slip if self.turn_slip is None else self.turn_slip

    @property
    def walk(self) -> float:
        """``position_walk``, or the odometry kind's."""
        if self.position_walk is None:
            return ODOMETRY_KINDS[self.odometry].position_walk
        return self.position_walk

    @property
    def straight_bias(self) -> bool:
        """``bias_from_straight``, or the odometry kind's."""
        if self.bias_from_straight is None:
            return ODOMETRY_KINDS[self.odometry].straight_bias
        return self.bias_from_straight


def yaw_rate_in_base(gyro, mount: Mount) -> float:
    """Yaw rate [rad/s] about base_link z from a gyro vector (3,) [rad/s] in the IMU frame of ``mount``."""
    return float((mount.rotation @ np.asarray(gyro, dtype=float).reshape(3))[2])


def quat_to_matrix(q) -> np.ndarray:
    """Rotation matrix (3, 3) of a unit quaternion ``(x, y, z, w)``."""
    x, y, z, w = (float(c) for c in q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def yaw_in_base(orientation, mount: Mount, covariance=None) -> tuple[float, float | None]:
    """Yaw [rad] of ``base_link`` in the IMU's world frame from the IMU frame's orientation ``(x, y, z,
    w)`` and its ``mount`` (``world_R_base = world_R_imu · base_R_imu^T``), and the variance of that yaw
    [rad²] from the orientation's 3×3 covariance about the IMU axes (None when not given): the
    covariance turned into the world frame, its vertical element."""
    world_imu = quat_to_matrix(orientation)
    world_base = world_imu @ mount.rotation.T
    yaw = math.atan2(world_base[1, 0], world_base[0, 0])
    if covariance is None:
        return yaw, None
    c = np.asarray(covariance, dtype=float).reshape(3, 3)
    return yaw, float((world_imu @ c @ world_imu.T)[2, 2])


class _Reacquire:
    """Counts a measurement's rejections in a row and says when to re-acquire it: after ``seconds`` of
    rejections and at least ``count`` of them."""

    def __init__(self, seconds: float, count: int) -> None:
        self.seconds, self.count = seconds, count
        self.reset()

    def reset(self) -> None:
        self.since: float | None = None
        self.n = 0

    def rejected(self, now: float) -> bool:
        """Note a rejection at ``now`` [s]; True when this one is to be re-acquired instead."""
        if self.since is None:
            self.since = now
        self.n += 1
        if self.n >= self.count and now - self.since >= self.seconds:
            self.reset()
            return True
        return False


class DeadReckoningEKF:
    """EKF over ``[x, y, yaw, v, b]`` (see the module docstring for models and Jacobians).

    ``counts`` says what was fused and rejected, by measurement and reason.
    """

    def __init__(self, config: EkfConfig | None = None, pose0: Pose2 = Pose2(), speed0: float = 0.0) -> None:
        self.config = config or EkfConfig()
        self._kf = ExtendedKalmanFilter(dim_x=5, dim_z=2)
        self.reset(pose0, speed0)

    # ------------------------------------------------------------------ state
    def reset(self, pose: Pose2, speed: float = 0.0, pose_std: tuple[float, float] | None = None) -> None:
        """Restart at ``pose`` with speed [m/s]; ``pose_std`` = (position [m], yaw [rad]) or the config's."""
        c = self.config
        pos_std, yaw_std = pose_std if pose_std is not None else (c.init_pos_std, c.init_yaw_std)
        self._kf.x = np.array([pose.x, pose.y, pose.yaw, speed, c.gyro_bias0])
        self._kf.P = np.diag([pos_std**2, pos_std**2, yaw_std**2, c.init_speed_std**2, c.init_bias_std**2])
        self.counts: Counter[str] = Counter()
        self._recent: deque[bool] = deque(maxlen=c.alarm_window)
        self.last_mahalanobis2 = float("nan")
        self._coast = 0.0  # [s] predicted without any yaw-rate input
        self.elapsed = 0.0  # [s] predicted in total
        self._gnss_streak = _Reacquire(c.gnss_recover_s, c.gnss_recover_fixes)
        self._yaw_streak = _Reacquire(c.gnss_recover_s, c.gnss_recover_fixes)

    @property
    def gnss_accepted(self) -> int:
        return self.counts["gnss fused"] + self.counts["gnss re-acquired"]

    @property
    def gnss_rejected(self) -> int:
        return self.counts["gnss rejected"]

    @property
    def x(self) -> np.ndarray:
        """State copy ``[x, y, yaw, v, b]``."""
        return self._kf.x.copy()

    @property
    def covariance(self) -> np.ndarray:
        """5×5 state covariance."""
        return self._kf.P.copy()

    def pose(self) -> Pose2:
        x = self._kf.x
        return Pose2(float(x[0]), float(x[1]), float(wrap_angle(x[2])))

    def pose_covariance(self) -> np.ndarray:
        """3×3 covariance of (x [m], y [m], yaw [rad])."""
        return self._kf.P[:3, :3].copy()

    @property
    def speed(self) -> float:
        return float(self._kf.x[3])

    @property
    def gyro_bias(self) -> float:
        return float(self._kf.x[4])

    @property
    def alarm(self) -> bool:
        """True while the rejected share of the last ``alarm_window`` fixes is ≥ ``alarm_fraction``."""
        n = len(self._recent)
        rejected = sum(not a for a in self._recent)
        return n >= self.config.alarm_window and rejected >= self.config.alarm_fraction * n

    # ------------------------------------------------------------ prediction
    def kinematic_yaw_rate(self, speed: float, steering: float) -> tuple[float, float]:
        """Yaw rate [rad/s] of the bicycle at ``speed`` [m/s] and ``steering`` [rad], and its 1σ [rad/s]
        (steering noise, model mismatch and slip)."""
        c = self.config
        w = speed * math.tan(steering) / c.wheelbase
        dk = 1.0 / (c.wheelbase * math.cos(steering) ** 2)
        var = (speed * c.steering_std * dk) ** 2 + c.kinematic_yaw_rate_std**2 + (c.slip * w) ** 2
        return w, math.sqrt(var)

    def odometry_yaw_rate(self, yaw_rate: float) -> tuple[float, float]:
        """True yaw rate [rad/s] from the odometry's ``yaw_rate`` [rad/s] (its turn scale taken out), and
        its 1σ [rad/s] (noise and slip)."""
        c = self.config
        w = yaw_rate / c.odom_turn_scale
        return w, math.hypot(c.twist_yaw_rate_std, c.slip * w)

    def predict(
        self,
        dt: float,
        yaw_rate: float | None = None,
        steering: float | None = None,
        odom_yaw_rate: float | None = None,
    ) -> None:
        """Propagate over ``dt`` [s] with the IMU yaw rate [rad/s] (bias-corrected inside) or, failing that,
        the kinematic yaw rate from ``steering`` [rad], or the odometry's yaw rate [rad/s] (its turn scale
        taken out inside); with none, yaw is held with ``no_yaw_rate_std``."""
        if dt <= 0.0:
            return
        c = self.config
        x, y, yaw, v, b = self._kf.x
        F = _EYE5.copy()
        if yaw_rate is not None:
            w = yaw_rate - b
            dw_dv, dw_db = 0.0, -1.0
            q_w = c.gyro_std**2
        elif steering is not None:
            k = math.tan(steering) / c.wheelbase
            w, std = self.kinematic_yaw_rate(v, steering)
            dw_dv, dw_db = k, 0.0
            q_w = std**2
        elif odom_yaw_rate is not None:
            w, std = self.odometry_yaw_rate(odom_yaw_rate)
            dw_dv, dw_db, q_w = 0.0, 0.0, std**2
        else:
            # Unknown yaw rate, persistent over the outage: var(yaw) grows as (no_yaw_rate_std * T)².
            w, dw_dv, dw_db = 0.0, 0.0, 0.0
            q_w = c.no_yaw_rate_std**2 * ((self._coast + dt) ** 2 - self._coast**2) / dt**2
        blind = yaw_rate is None and steering is None and odom_yaw_rate is None
        self._coast = self._coast + dt if blind else 0.0
        self.elapsed += dt
        m = yaw + 0.5 * w * dt
        sm, cm = np.sin(m), np.cos(m)
        self._kf.x = np.array([x + v * cm * dt, y + v * sm * dt, wrap_angle(yaw + w * dt), v, b])
        # d m / d(v, b) = dt/2 * dw/d(v, b)
        F[0, 2], F[1, 2] = -v * sm * dt, v * cm * dt
        F[0, 3] = cm * dt - v * sm * dt * 0.5 * dt * dw_dv
        F[1, 3] = sm * dt + v * cm * dt * 0.5 * dt * dw_dv
        F[0, 4] = -v * sm * dt * 0.5 * dt * dw_db
        F[1, 4] = v * cm * dt * 0.5 * dt * dw_db
        F[2, 3], F[2, 4] = dw_dv * dt, dw_db * dt
        # Process noise: yaw-rate input noise through G = d f / d w, plus random walks.
        G = np.array([-v * sm * 0.5 * dt * dt, v * cm * 0.5 * dt * dt, dt, 0.0, 0.0])
        Q = G[:, None] * G
        Q *= q_w
        Q.reshape(-1)[::6] += (  # the diagonal
            c.walk**2 * dt,
            c.walk**2 * dt,
            c.yaw_walk**2 * dt,
            c.accel_std**2 * dt,
            (c.gyro_bias_walk**2 * dt) if yaw_rate is not None else 0.0,
        )
        self._kf.F = F
        self._kf.P = F @ self._kf.P @ F.T + Q

    # ---------------------------------------------------------- measurements
    def _update_scalar(self, z: float, j: int, var: float, only: int | None = None) -> float:
        """Kalman update of a direct scalar observation of state ``j`` (H = e_j), Joseph form; with
        ``only`` the gain is restricted to that state (Schmidt update). Returns the state change.
        Closed form rather than filterpy's general ``update`` because it runs at the odometry rate."""
        P = self._kf.P
        s = P[j, j] + var
        K = P[:, j] / s
        if only is not None:
            K = np.where(np.arange(5) == only, K, 0.0)
        r = z - self._kf.x[j]
        if j == _YAW:
            r = wrap_angle(r)
        dx = K * r
        self._kf.x = self._kf.x + dx
        A = _EYE5.copy()
        A[:, j] -= K
        self._kf.P = A @ P @ A.T + np.outer(K, K) * var
        return float(dx[j])

    def speed_std(self, speed: float) -> float:
        """1σ [m/s] of an odometry speed reading of ``speed`` [m/s] (noise and slip)."""
        c = self.config
        return math.hypot(c.wheel_speed_std, c.speed_slip * speed)

    def update_speed(self, speed: float, std: float | None = None) -> None:
        """Forward speed [m/s] as the wheels (or the odometry) report it; its speed scale is taken out."""
        c = self.config
        s = self.speed_std(speed) if std is None else std
        self._update_scalar(speed / c.odom_speed_scale, _V, (s / c.odom_speed_scale) ** 2)

    def update_bias(self, gyro_yaw_rate: float, reference_yaw_rate: float, variance: float, why: str) -> bool:
        """Observe the gyro bias from ``gyro - reference`` [rad/s] with ``variance`` [(rad/s)²] (gyro
        noise over the averaging interval plus the reference's); ``why`` names the reference
        (``standstill``, ``straight``). Gated, bounded, gain on ``b`` only; False if gated out."""
        c = self.config
        z = gyro_yaw_rate - reference_yaw_rate
        P = self._kf.P
        d2 = (z - self._kf.x[_B]) ** 2 / (P[_B, _B] + variance)
        if d2 > c.bias_gate_chi2:
            self.counts[f"bias rejected ({why})"] += 1
            return False
        b0 = self._kf.x[_B]
        self._update_scalar(z, _B, variance, only=_B)
        b = float(np.clip(self._kf.x[_B], b0 - c.bias_max_step, b0 + c.bias_max_step))
        if b != self._kf.x[_B]:
            self.counts["bias step clipped"] += 1
        self._kf.x[_B] = float(np.clip(b, -c.gyro_bias_max, c.gyro_bias_max))
        self.counts[f"bias {why}"] += 1
        return True

    def update_yaw(self, yaw: float, variance: float) -> bool:
        """Fuse an absolute yaw [rad] with ``variance`` [rad²] (gated; re-acquired after rejections in a
        row, as GNSS is); False if gated out."""
        c = self.config
        r = wrap_angle(yaw - self._kf.x[_YAW])
        d2 = r * r / (self._kf.P[_YAW, _YAW] + variance)
        verdict = "yaw fused"
        if d2 > c.yaw_gate_chi2:
            if not self._yaw_streak.rejected(self.elapsed):
                self.counts["yaw rejected"] += 1
                return False
            self._kf.P[_YAW, _YAW] += r * r
            verdict = "yaw re-acquired"
        else:
            self._yaw_streak.reset()
        self._update_scalar(yaw, _YAW, variance)
        self._kf.x[_YAW] = wrap_angle(self._kf.x[_YAW])
        self.counts[verdict] += 1
        return True

    def update_gnss(self, xy, std: float = 1.0, covariance=None) -> bool:
        """Fuse a GNSS fix at local ENU ``xy`` [m] with the receiver's 2×2 ``covariance`` [m²] (or 1σ
        horizontal ``std`` [m]), both times ``gnss_std_scale²``; False if gated out (see the module doc
        for the gate and the re-acquisition)."""
        c = self.config
        ax, ay = c.gnss_lever_arm
        z = np.asarray(xy, dtype=float).reshape(2)
        s_, c_ = np.sin(self._kf.x[2]), np.cos(self._kf.x[2])

        def hx(st):
            sy, cy = np.sin(st[2]), np.cos(st[2])
            return np.array([st[0] + ax * cy - ay * sy, st[1] + ax * sy + ay * cy])

        H = np.array([[1.0, 0.0, -ax * s_ - ay * c_, 0.0, 0.0], [0.0, 1.0, ax * c_ - ay * s_, 0.0, 0.0]])
        R = np.eye(2) * std**2 if covariance is None else np.asarray(covariance, dtype=float).reshape(2, 2)
        R = R * c.gnss_std_scale**2
        r = z - hx(self._kf.x)
        S = H @ self._kf.P @ H.T + R
        d2 = float(r @ np.linalg.solve(S, r))
        self.last_mahalanobis2 = d2
        ok = d2 <= c.gate_chi2
        self._recent.append(ok)
        verdict = "gnss fused"
        if not ok:
            if not self._gnss_streak.rejected(self.elapsed):
                self.counts["gnss rejected"] += 1
                return False
            # the estimate has left the fixes: widen the position covariance along this fix's innovation
            self._kf.P[:2, :2] += np.outer(r, r)
            verdict = "gnss re-acquired"
        else:
            self._gnss_streak.reset()
        self.counts[verdict] += 1
        self._kf.update(z, lambda _x: H, hx, R=R)
        self._kf.x[2] = wrap_angle(self._kf.x[2])
        return True

    def update_gnss_lonlat(self, projection, lat: float, lon: float, std: float, covariance=None) -> bool:
        """:meth:`update_gnss` of a WGS84 fix [deg], moved to local ENU by ``projection``
        (a ``mapping.geo.LocalProjection``)."""
        return self.update_gnss(projection.to_local([[float(lon), float(lat)]])[0], std, covariance)


class SensorFusion:
    """Time-stamped readings into a :class:`DeadReckoningEKF`, in the order they come.

    Each call predicts from the last reading's stamp to this one's with the freshest yaw-rate source
    (the gyro, else the steering angle with the wheel speed, else the odometry's yaw rate; a source
    silent for ``input_timeout`` is not used) and then applies the reading. A reading older than the
    last one is applied without prediction. The gyro is averaged between odometry readings; at each
    odometry reading that average observes the bias when the robot is still or driving straight.
    """

    def __init__(self, ekf: DeadReckoningEKF) -> None:
        self.ekf = ekf
        self.t: float | None = None
        self._gyro: tuple[float, float] | None = None  # (stamp, base yaw rate)
        self._steer: tuple[float, float] | None = None
        self._odom_w: tuple[float, float] | None = None
        self._speed: tuple[float, float] | None = None
        self._gyro_sum, self._gyro_n = 0.0, 0
        self._still_since: float | None = None

    def _fresh(self, reading: tuple[float, float] | None, t: float) -> float | None:
        if reading is None or t - reading[0] > self.ekf.config.input_timeout:
            return None
        return reading[1]

    def _predict_to(self, t: float) -> None:
        if self.t is None:
            self.t = t
            return
        dt = t - self.t
        if dt <= 0.0:
            return
        gyro = self._fresh(self._gyro, t)
        steer = self._fresh(self._steer, t) if gyro is None else None
        odom_w = self._fresh(self._odom_w, t) if gyro is None and steer is None else None
        self.ekf.predict(dt, yaw_rate=gyro, steering=steer, odom_yaw_rate=odom_w)
        self.t = t

    # ----------------------------------------------------------------- readings
    def imu(self, t: float, yaw_rate: float, yaw: float | None = None, yaw_var: float | None = None) -> None:
        """Gyro yaw rate about base_link z [rad/s] at ``t`` [s] (it drives the prediction of the interval
        that ends at ``t``) and, with ``imu_yaw``, the IMU's yaw of base_link [rad] with its variance."""
        self._gyro = (t, yaw_rate)
        self._predict_to(t)
        self._gyro_sum += yaw_rate
        self._gyro_n += 1
        c = self.ekf.config
        if c.imu_yaw and yaw is not None:
            var = c.imu_yaw_std**2 if c.imu_yaw_std is not None else yaw_var
            if var is None:
                self.ekf.counts["yaw without a variance"] += 1
            else:
                self.ekf.update_yaw(wrap_angle(yaw + math.radians(c.imu_yaw_offset_deg)), var)

    def steering(self, t: float, angle: float) -> None:
        """Steering angle [rad] (Ackermann)."""
        self._predict_to(t)
        self._steer = (t, angle)

    def wheels(self, t: float, speed: float) -> None:
        """Wheel speed [m/s] (Ackermann: the drive encoder)."""
        self._predict_to(t)
        self.ekf.update_speed(speed)
        self._speed = (t, speed)
        steer = self._fresh(self._steer, t)
        straight = steer is not None and abs(steer) <= self.ekf.config.bias_max_steering
        ref = self.ekf.kinematic_yaw_rate(speed, steer) if straight else None
        self._observe_bias(t, speed, 0.0, ref, kind="steering")  # steered wheels cannot turn on the spot

    def odometry(self, t: float, speed: float, yaw_rate: float) -> None:
        """Odometry twist: forward speed [m/s] and yaw rate [rad/s] (robots without a steering encoder)."""
        self._predict_to(t)
        self.ekf.update_speed(speed)
        self._speed = (t, speed)
        self._odom_w = (t, yaw_rate)
        ref = self.ekf.odometry_yaw_rate(yaw_rate)
        self._observe_bias(t, speed, abs(yaw_rate), ref, kind="twist")

    def gnss(self, t: float, xy, std: float, covariance=None) -> bool:
        """A GNSS fix at local ENU ``xy`` [m] (see :meth:`DeadReckoningEKF.update_gnss`)."""
        self._predict_to(t)
        return self.ekf.update_gnss(xy, std, covariance)

    # ----------------------------------------------------------------- the gyro bias
    def _observe_bias(self, t: float, speed: float, odom_turn: float, ref, kind: str) -> None:
        """At an odometry reading: the gyro averaged since the previous one against the yaw rate the
        robot has when it is still (0) or driving straight (``ref``: rate, 1σ), when it is either."""
        c = self.ekf.config
        n, total = self._gyro_n, self._gyro_sum
        self._gyro_sum, self._gyro_n = 0.0, 0
        still = abs(speed) < c.still_speed and odom_turn < c.still_yaw_rate
        if not still:
            self._still_since = None
        elif self._still_since is None:
            self._still_since = t
        if n == 0 or self._fresh(self._gyro, t) is None:
            return
        gyro = total / n
        noise = c.gyro_std**2 / n
        if still:
            if t - self._still_since >= c.still_time:
                self.ekf.update_bias(gyro, 0.0, noise, "standstill")
            return
        if ref is None or abs(speed) < c.bias_min_speed or not c.straight_bias:
            return
        if self.ekf.covariance[_B, _B] <= c.straight_yaw_rate_std**2:
            return  # the bias is already known better than the odometry's straight line is
        w_ref, std = ref
        if kind == "twist" and (
            abs(w_ref) > c.straight_yaw_rate or abs(gyro - self.ekf.gyro_bias) > c.straight_yaw_rate
        ):
            return  # turning: neither the odometry nor the gyro says it drives straight
        self.ekf.update_bias(gyro, w_ref, noise + std**2 + c.straight_yaw_rate_std**2, "straight")
