"""Dead-reckoning EKF on the rear-axle bicycle model, with gated GNSS fixes.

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

where ``w = g - b`` with ``g`` the measured IMU yaw rate (gyro mode), or ``w = v tan(delta) / L`` from the
steering angle ``delta`` and wheelbase ``L`` when no IMU is present (kinematic mode; ``b`` is then frozen).

Jacobian ``F = df/dstate`` (gyro mode; ``s = sin(m)``, ``c = cos(m)``, and ``dm/db = -dt/2``)::

    dx'/dyaw = -v s dt        dx'/dv = c dt        dx'/db = -v s dt * (-dt/2) =  v s dt²/2
    dy'/dyaw =  v c dt        dy'/dv = s dt        dy'/db =  v c dt * (-dt/2) = -v c dt²/2
    dyaw'/db = -dt

all other off-diagonal terms are 0 and the diagonal is 1.  In kinematic mode ``w`` depends on ``v``
instead: ``dyaw'/dv = tan(delta) dt / L``, ``dx'/dv = c dt - v s dt²/2 * tan(delta)/L``,
``dy'/dv = s dt + v c dt²/2 * tan(delta)/L`` and the ``b`` column is zero.

Measurements:

* wheel speed ``z = v``: ``H = [0, 0, 0, 1, 0]``.
* gyro-vs-kinematics bias pseudo-measurement ``z = g - v_w tan(delta) / L``, ``h = b``,
  ``H = [0, 0, 0, 0, 1]`` (only above ``bias_min_speed`` and below ``bias_max_steering``, where the
  wheel-speed scale error does not matter and slip is small; its variance adds the gyro, wheel-speed and
  steering noise propagated through ``v tan(delta)/L`` and a model-mismatch term for slip).  In twist mode
  the odometry yaw rate plays the kinematic role.
* GNSS fix of the antenna at lever arm ``(ax, ay)`` in ``base_link``::

      h = [x + ax cos(yaw) - ay sin(yaw),  y + ax sin(yaw) + ay cos(yaw)]
      H = [[1, 0, -ax sin(yaw) - ay cos(yaw), 0, 0],
           [0, 1,  ax cos(yaw) - ay sin(yaw), 0, 0]]

  gated by the squared Mahalanobis distance ``d² = r^T S^-1 r`` against ``gate_chi2`` (chi-square 99.9 %,
  2 dof = 13.82).  Rejections are counted; the alarm is raised while the fraction of rejected fixes among
  the last ``alarm_window`` fixes reaches ``alarm_fraction``.

Missing inputs (outages) are simply passed as ``None``: the filter then predicts only, with the speed held
by the random-walk model and the covariance growing (with no yaw-rate input at all the yaw variance grows
as ``(no_yaw_rate_std * T)²`` over the coasting time ``T``: the unknown turn rate persists).

The state and covariance live in a filterpy ``ExtendedKalmanFilter``, whose ``update`` fuses the GNSS fixes;
the scalar speed and bias observations use the same Joseph-form update written out in closed form (they
run at the odometry rate).
"""

from __future__ import annotations

from collections import deque

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from pydantic import BaseModel, ConfigDict, Field

from perception.geometry import Mount, Pose2, wrap_angle

CHI2_2DOF_999 = 13.815510557964274  # chi-square 99.9 % quantile, 2 degrees of freedom


class EkfConfig(BaseModel):
    """Noise model and gating of :class:`DeadReckoningEKF` (all 1σ)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    wheelbase: float = Field(0.85, gt=0.0, description="[m] rear to front axle")
    gnss_lever_arm: tuple[float, float] = Field((0.0, 0.0), description="[m] antenna x, y in base_link")
    wheel_speed_std: float = Field(0.05, gt=0.0, description="[m/s] wheel-speed measurement noise")
    steering_std: float = Field(0.01, ge=0.0, description="[rad] steering-angle measurement noise")
    gyro_std: float = Field(0.005, ge=0.0, description="[rad/s] yaw-rate noise per sample")
    gyro_bias_walk: float = Field(1e-4, ge=0.0, description="[rad/s/sqrt(s)] bias random walk")
    accel_std: float = Field(1.0, gt=0.0, description="[m/s²] speed random walk (unmodelled acceleration)")
    position_walk: float = Field(0.02, ge=0.0, description="[m/sqrt(s)] lateral slip / model error")
    yaw_walk: float = Field(0.005, ge=0.0, description="[rad/sqrt(s)] yaw model error")
    no_yaw_rate_std: float = Field(0.3, gt=0.0, description="[rad/s] yaw-rate uncertainty with no yaw input")
    kinematic_yaw_rate_std: float = Field(0.05, gt=0.0, description="[rad/s] bicycle-model mismatch (slip)")
    twist_yaw_rate_std: float = Field(0.05, gt=0.0, description="[rad/s] odometry yaw-rate noise (twist)")
    bias_min_speed: float = Field(0.2, ge=0.0, description="[m/s] bias is observed above this speed only")
    bias_max_steering: float = Field(
        0.05, ge=0.0, description="[rad] bias observed near straight driving only (scale errors vanish)"
    )
    init_pos_std: float = Field(1.0, gt=0.0, description="[m]")
    init_yaw_std: float = Field(0.1, gt=0.0, description="[rad]")
    init_speed_std: float = Field(0.5, gt=0.0, description="[m/s]")
    init_bias_std: float = Field(0.01, gt=0.0, description="[rad/s]")
    gnss_std_scale: float = Field(
        1.0, gt=0.0, description="multiplies the receiver's std (it under-reports time-correlated errors)"
    )
    gate_chi2: float = Field(CHI2_2DOF_999, gt=0.0, description="GNSS gate on d² (2 dof)")
    alarm_window: int = Field(20, ge=1, description="number of recent fixes watched by the alarm")
    alarm_fraction: float = Field(0.5, gt=0.0, le=1.0, description="rejected share that raises the alarm")


def yaw_rate_in_base(gyro, mount: Mount) -> float:
    """Yaw rate [rad/s] about base_link z from a gyro vector (3,) [rad/s] in the IMU frame of ``mount``."""
    return float((mount.rotation @ np.asarray(gyro, dtype=float).reshape(3))[2])


class DeadReckoningEKF:
    """EKF over ``[x, y, yaw, v, b]`` (see the module docstring for models and Jacobians)."""

    def __init__(self, config: EkfConfig | None = None, pose0: Pose2 = Pose2(), speed0: float = 0.0) -> None:
        self.config = config or EkfConfig()
        self._kf = ExtendedKalmanFilter(dim_x=5, dim_z=2)
        self.reset(pose0, speed0)

    # ------------------------------------------------------------------ state
    def reset(self, pose: Pose2, speed: float = 0.0, pose_std: tuple[float, float] | None = None) -> None:
        """Restart at ``pose`` with speed [m/s]; ``pose_std`` = (position [m], yaw [rad]) or the config's."""
        c = self.config
        pos_std, yaw_std = pose_std if pose_std is not None else (c.init_pos_std, c.init_yaw_std)
        self._kf.x = np.array([pose.x, pose.y, pose.yaw, speed, 0.0])
        self._kf.P = np.diag([pos_std**2, pos_std**2, yaw_std**2, c.init_speed_std**2, c.init_bias_std**2])
        self.gnss_accepted = 0
        self.gnss_rejected = 0
        self._recent: deque[bool] = deque(maxlen=c.alarm_window)
        self.last_mahalanobis2 = float("nan")
        self._coast = 0.0  # [s] predicted without any yaw-rate input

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
    def predict(
        self,
        dt: float,
        yaw_rate: float | None = None,
        steering: float | None = None,
        odom_yaw_rate: float | None = None,
    ) -> None:
        """Propagate over ``dt`` [s] with the IMU yaw rate [rad/s] (bias-corrected inside) or, failing that,
        the kinematic yaw rate from ``steering`` [rad], or an unbiased odometry yaw rate [rad/s]; with none,
        yaw is held with ``no_yaw_rate_std``."""
        if dt <= 0.0:
            return
        c = self.config
        x, y, yaw, v, b = self._kf.x
        F = np.eye(5)
        if yaw_rate is not None:
            w = yaw_rate - b
            dw_dv, dw_db = 0.0, -1.0
            q_w = c.gyro_std**2
        elif steering is not None:
            k = np.tan(steering) / c.wheelbase
            w = v * k
            dw_dv, dw_db = k, 0.0
            q_w = (v * c.steering_std / (c.wheelbase * np.cos(steering) ** 2)) ** 2
            q_w += c.kinematic_yaw_rate_std**2
        elif odom_yaw_rate is not None:
            w, dw_dv, dw_db, q_w = odom_yaw_rate, 0.0, 0.0, c.twist_yaw_rate_std**2
        else:
            # Unknown yaw rate, persistent over the outage: var(yaw) grows as (no_yaw_rate_std * T)².
            w, dw_dv, dw_db = 0.0, 0.0, 0.0
            q_w = c.no_yaw_rate_std**2 * ((self._coast + dt) ** 2 - self._coast**2) / dt**2
        blind = yaw_rate is None and steering is None and odom_yaw_rate is None
        self._coast = self._coast + dt if blind else 0.0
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
        Q = np.outer(G, G) * q_w
        Q += np.diag(
            [
                c.position_walk**2 * dt,
                c.position_walk**2 * dt,
                c.yaw_walk**2 * dt,
                c.accel_std**2 * dt,
                (c.gyro_bias_walk**2 * dt) if yaw_rate is not None else 0.0,
            ]
        )
        self._kf.F = F
        self._kf.P = F @ self._kf.P @ F.T + Q

    # ---------------------------------------------------------- measurements
    def _update_scalar(self, z: float, j: int, var: float) -> None:
        """Kalman update of a direct scalar observation of state ``j`` (H = e_j), Joseph form.  Closed form
        rather than filterpy's general ``update`` because it runs at the full odometry rate."""
        P = self._kf.P
        s = P[j, j] + var
        K = P[:, j] / s
        self._kf.x = self._kf.x + K * (z - self._kf.x[j])
        A = np.eye(5)
        A[:, j] -= K
        self._kf.P = A @ P @ A.T + np.outer(K, K) * var

    def update_speed(self, speed: float, std: float | None = None) -> None:
        """Forward speed [m/s] from the wheels (or odometry)."""
        s = self.config.wheel_speed_std if std is None else std
        self._update_scalar(speed, 3, s * s)

    def update_bias(self, gyro_yaw_rate: float, reference_yaw_rate: float, reference_std: float) -> None:
        """Observe the gyro bias from ``gyro - reference`` [rad/s] (reference: kinematic or odometry rate)."""
        var = self.config.gyro_std**2 + reference_std**2
        self._update_scalar(gyro_yaw_rate - reference_yaw_rate, 4, var)

    def update_gnss(self, xy, std: float) -> bool:
        """Fuse a GNSS fix at local ENU ``xy`` [m] with 1σ horizontal ``std`` [m]; False if gated out."""
        c = self.config
        ax, ay = c.gnss_lever_arm
        z = np.asarray(xy, dtype=float).reshape(2)
        s_, c_ = np.sin(self._kf.x[2]), np.cos(self._kf.x[2])

        def hx(st):
            sy, cy = np.sin(st[2]), np.cos(st[2])
            return np.array([st[0] + ax * cy - ay * sy, st[1] + ax * sy + ay * cy])

        H = np.array([[1.0, 0.0, -ax * s_ - ay * c_, 0.0, 0.0], [0.0, 1.0, ax * c_ - ay * s_, 0.0, 0.0]])
        R = np.eye(2) * (std * c.gnss_std_scale) ** 2
        r = z - hx(self._kf.x)
        S = H @ self._kf.P @ H.T + R
        d2 = float(r @ np.linalg.solve(S, r))
        self.last_mahalanobis2 = d2
        ok = d2 <= c.gate_chi2
        self._recent.append(ok)
        if not ok:
            self.gnss_rejected += 1
            return False
        self.gnss_accepted += 1
        self._kf.update(z, lambda _x: H, hx, R=R)
        self._kf.x[2] = wrap_angle(self._kf.x[2])
        return True

    def update_gnss_lonlat(self, projection, lat: float, lon: float, std: float) -> bool:
        """:meth:`update_gnss` of a WGS84 fix [deg], moved to local ENU by ``projection``
        (a ``mapping.geo.LocalProjection``)."""
        return self.update_gnss(projection.to_local([[float(lon), float(lat)]])[0], std)

    # ------------------------------------------------------------- one step
    def step(
        self, dt: float, wheel_speed: float | None, steering: float | None, yaw_rate: float | None
    ) -> None:
        """Ackermann robot: wheel speed [m/s], steering angle [rad], IMU yaw rate about base z [rad/s].

        The readings describe the interval of length ``dt`` [s] that ends now; any may be ``None`` (outage).
        Order: speed update, bias pseudo-measurement (gyro vs bicycle kinematics), prediction.
        """
        c = self.config
        if wheel_speed is not None:
            self.update_speed(wheel_speed)
        straight = steering is not None and abs(steering) <= c.bias_max_steering
        moving = wheel_speed is not None and abs(wheel_speed) >= c.bias_min_speed
        if yaw_rate is not None and straight and moving:
            k = np.tan(steering) / c.wheelbase
            dk_ddelta = 1.0 / (c.wheelbase * np.cos(steering) ** 2)
            ref_std = np.sqrt(
                (k * c.wheel_speed_std) ** 2
                + (wheel_speed * c.steering_std * dk_ddelta) ** 2
                + c.kinematic_yaw_rate_std**2
            )
            self.update_bias(yaw_rate, wheel_speed * k, float(ref_std))
        self.predict(dt, yaw_rate=yaw_rate, steering=steering)

    def step_twist(
        self, dt: float, speed: float | None, odom_yaw_rate: float | None, yaw_rate: float | None = None
    ) -> None:
        """Generic odometry twist (other robots' logs): forward speed [m/s], odometry yaw rate [rad/s] and an
        optional IMU yaw rate [rad/s].  With the IMU, its rate drives the yaw and the odometry rate only
        observes the gyro bias (with ``twist_yaw_rate_std``); without it, the odometry rate drives the yaw."""
        c = self.config
        if speed is not None:
            self.update_speed(speed)
        if yaw_rate is not None:
            if odom_yaw_rate is not None and speed is not None and abs(speed) >= c.bias_min_speed:
                self.update_bias(yaw_rate, odom_yaw_rate, c.twist_yaw_rate_std)
            self.predict(dt, yaw_rate=yaw_rate)
        elif odom_yaw_rate is not None:
            self.predict(dt, odom_yaw_rate=odom_yaw_rate)
        else:
            self.predict(dt)
