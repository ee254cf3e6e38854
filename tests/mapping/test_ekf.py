"""DeadReckoningEKF and SensorFusion on simulated Ackermann and skid-steer logs with known truth."""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import numpy as np
import pytest

from mapping.ekf import (
    CHI2_2DOF_999,
    DeadReckoningEKF,
    EkfConfig,
    SensorFusion,
    quat_to_matrix,
    yaw_in_base,
    yaw_rate_in_base,
)
from perception.geometry import Mount, Pose2, wrap_angle

L = 0.85  # wheelbase [m]
DT = 0.02  # 50 Hz
GNSS_EVERY = 10  # 5 Hz
GNSS_STD = 0.5


@dataclass
class Log:
    t: np.ndarray  # (N,) end of interval i [s]
    truth: np.ndarray  # (N+1, 3) x, y, yaw at the end of each interval (row 0 = start)
    wheel: np.ndarray  # (N,) measured wheel speed over interval i [m/s]
    steer: np.ndarray  # (N,) measured steering [rad]
    gyro: np.ndarray  # (N,) measured yaw rate [rad/s]
    odom_w: np.ndarray  # (N,) odometry yaw rate (twist) [rad/s]
    gnss: np.ndarray  # (N, 2) fix at the end of interval i (NaN where none)
    bias: float


def simulate(
    rng: np.random.Generator,
    duration: float = 120.0,
    turn_scale: float = 1.05,
    still: tuple[float, float] | None = None,
    bias: float = 0.02,
) -> Log:
    """Rear-axle bicycle, speed 1–2 m/s, weaving steering (standing still over ``still`` [s]); noisy
    sensors, gyro bias, 3 % wheel scale error, an odometry yaw rate ``turn_scale`` times the true one."""
    n = int(duration / DT)
    t = (np.arange(n) + 1) * DT
    v = 1.5 + 0.5 * np.sin(2 * np.pi * t / 40.0)
    if still is not None:
        v[(t >= still[0]) & (t < still[1])] = 0.0
    delta = 0.25 * np.sin(2 * np.pi * t / 25.0) + 0.1 * np.sin(2 * np.pi * t / 7.0)
    w = v * np.tan(delta) / L
    truth = np.zeros((n + 1, 3))
    for i in range(n):
        x, y, yaw = truth[i]
        m = yaw + 0.5 * w[i] * DT
        truth[i + 1] = (x + v[i] * np.cos(m) * DT, y + v[i] * np.sin(m) * DT, yaw + w[i] * DT)
    gnss = np.full((n, 2), np.nan)
    idx = np.arange(GNSS_EVERY - 1, n, GNSS_EVERY)
    gnss[idx] = truth[idx + 1, :2] + rng.normal(0.0, GNSS_STD, (idx.size, 2))
    return Log(
        t=t,
        truth=truth,
        wheel=np.where(v > 0, v * 1.03 + rng.normal(0.0, 0.05, n), 0.0),
        steer=delta + 0.003 + rng.normal(0.0, 0.01, n),
        gyro=w + bias + rng.normal(0.0, 0.005, n),
        odom_w=w * turn_scale + rng.normal(0.0, 0.03, n) * (v > 0),
        gnss=gnss,
        bias=bias,
    )


def raw_odometry(log: Log, yaw_rate: np.ndarray) -> np.ndarray:
    """Integrate measured wheel speed and a yaw rate with no estimation at all."""
    p = np.zeros((len(log.wheel) + 1, 3))
    for i, (v, w) in enumerate(zip(log.wheel, yaw_rate)):
        x, y, yaw = p[i]
        m = yaw + 0.5 * w * DT
        p[i + 1] = (x + v * np.cos(m) * DT, y + v * np.sin(m) * DT, yaw + w * DT)
    return p


def run(log: Log, mode: str = "bicycle", use_gnss=lambda i: True, config: EkfConfig | None = None):
    """Feed the log through SensorFusion as a robot would deliver it; returns the pose after each
    interval (N+1, 3) and the filter."""
    ekf = DeadReckoningEKF(config or EkfConfig(wheelbase=L), Pose2(), speed0=log.wheel[0])
    fusion = SensorFusion(ekf)
    fusion.imu(0.0, log.gyro[0]) if mode != "twist_no_imu" else fusion.odometry(0.0, log.wheel[0], 0.0)
    out = np.zeros((len(log.wheel) + 1, 3))
    for i, t in enumerate(log.t):
        if mode == "bicycle":
            fusion.steering(t, log.steer[i])
            fusion.imu(t, log.gyro[i])
            fusion.wheels(t, log.wheel[i])
        elif mode == "twist":
            fusion.imu(t, log.gyro[i])
            fusion.odometry(t, log.wheel[i], log.odom_w[i])
        else:  # twist without IMU
            fusion.odometry(t, log.wheel[i], log.odom_w[i])
        if not np.isnan(log.gnss[i, 0]) and use_gnss(i):
            fusion.gnss(t, log.gnss[i], GNSS_STD)
        out[i + 1] = ekf.pose().as_array()
    return out, ekf


def pos_rmse(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((a[:, :2] - b[:, :2]) ** 2, axis=1))))


@pytest.fixture(scope="module")
def log() -> Log:
    return simulate(np.random.default_rng(7))


@pytest.fixture(scope="module")
def fused(log):
    """The bicycle-mode EKF with every fix, run once; tests that go on feeding it take a deep copy."""
    return run(log)


def test_ekf_with_gnss_beats_raw_odometry_and_learns_the_bias_driving_straight(log, fused):
    est, ekf = fused
    raw = raw_odometry(log, log.gyro)
    e_ekf, e_raw = pos_rmse(est, log.truth), pos_rmse(raw, log.truth)
    assert e_ekf < 0.35
    assert e_ekf < 0.1 * e_raw
    assert abs(ekf.gyro_bias - log.bias) < 0.005
    assert ekf.counts["bias straight"] > 100 and ekf.counts["gnss fused"] > 500
    assert ekf.gnss_rejected <= 2 and not ekf.alarm  # 0.1 % false-rejection rate expected


def test_without_gnss_the_bias_learnt_driving_straight_beats_raw_odometry(log):
    est, ekf = run(log, use_gnss=lambda i: False)
    raw = raw_odometry(log, log.gyro)
    e_ekf, e_raw = pos_rmse(est, log.truth), pos_rmse(raw, log.truth)
    assert e_ekf < 0.5 * e_raw
    assert abs(ekf.gyro_bias - log.bias) < 0.01


def test_the_bias_is_learnt_at_standstill_and_not_while_a_skid_steer_turns():
    """A skid-steer whose odometry turns 0.8 of the truth: its yaw rate is no reference in turns (nor,
    by default, driving straight); standing still for 10 s the bias is read off the gyro."""
    rng = np.random.default_rng(3)
    lg = simulate(rng, duration=80.0, turn_scale=0.8, still=(40.0, 50.0), bias=0.01)
    cfg = EkfConfig(odometry="skid_steer")
    _, ekf = run(lg, mode="twist", use_gnss=lambda i: False, config=cfg)
    assert ekf.counts["bias standstill"] > 100 and ekf.counts["bias straight"] == 0
    assert ekf.gyro_bias == pytest.approx(lg.bias, abs=0.001)
    # before the standstill nothing was learnt from the odometry's wrong turn rates
    early = simulate(np.random.default_rng(3), duration=39.0, turn_scale=0.8, bias=0.01)
    _, ekf0 = run(early, mode="twist", use_gnss=lambda i: False, config=cfg)
    assert ekf0.gyro_bias == 0.0 and sum(ekf0.counts.values()) == 0


def test_bias_observations_are_gated_bounded_and_move_only_the_bias(fused):
    ekf = copy.deepcopy(fused[1])
    before, b0 = ekf.pose(), ekf.gyro_bias
    assert not ekf.update_bias(b0 + 0.5, 0.0, 1e-6, "straight")  # far off: gated out
    assert ekf.counts["bias rejected (straight)"] == 1 and ekf.gyro_bias == b0
    ekf._kf.P[4, 4] = 1.0  # a bias the filter knows nothing about accepts anything, but in bounded steps
    clipped = ekf.counts["bias step clipped"]
    assert ekf.update_bias(b0 + 0.5, 0.0, 1e-6, "standstill")
    assert ekf.gyro_bias == pytest.approx(b0 + ekf.config.bias_max_step)
    assert ekf.counts["bias step clipped"] == clipped + 1
    assert ekf.pose() == before  # a Schmidt update: the pose does not move


def test_gnss_jump_of_20_m_is_rejected_and_counted(fused):
    ekf = copy.deepcopy(fused[1])
    before, rejected = ekf.pose(), ekf.gnss_rejected
    fix = np.array([before.x + 20.0, before.y])
    assert not ekf.update_gnss(fix, GNSS_STD)
    assert ekf.last_mahalanobis2 > CHI2_2DOF_999
    assert ekf.gnss_rejected == rejected + 1
    assert ekf.pose() == before
    assert not ekf.alarm  # one outlier is not an alarm
    # a plausible fix right afterwards is still accepted
    assert ekf.update_gnss(np.array([before.x + 0.3, before.y - 0.2]), GNSS_STD)


def test_the_gate_reads_the_receivers_covariance(fused):
    """A fix 3 m off along the receiver's loose axis (east, σ 3 m) passes; the same offset along its
    tight axis (north, σ 0.3 m) does not."""
    ekf = copy.deepcopy(fused[1])
    p = ekf.pose()
    cov = (9.0, 0.0, 0.0, 0.09)
    assert ekf.update_gnss(np.array([p.x + 3.0, p.y]), covariance=cov)
    assert not ekf.update_gnss(np.array([p.x, p.y + 3.0]), covariance=cov)


def test_a_multipath_burst_is_rejected_and_a_lost_estimate_is_reacquired(log):
    """Fixes 20 m off for 6 s (less than gnss_recover_s): all rejected, the estimate stays, the alarm is
    raised. Then the estimate is thrown 30 m off: the fixes are rejected for gnss_recover_s, re-acquired,
    and the estimate is back on them."""
    n = len(log.wheel)
    burst = (n // 3, n // 3 + int(6.0 / DT))
    lost = int(n * 0.6)
    ekf = DeadReckoningEKF(EkfConfig(wheelbase=L), Pose2(), speed0=log.wheel[0])
    fusion = SensorFusion(ekf)
    alarms, errs = [], []
    for i, t in enumerate(log.t):
        fusion.steering(t, log.steer[i])
        fusion.imu(t, log.gyro[i])
        fusion.wheels(t, log.wheel[i])
        if i == lost:
            ekf._kf.x[0] += 30.0
        if not np.isnan(log.gnss[i, 0]):
            jumped = burst[0] <= i < burst[1]
            fusion.gnss(t, log.gnss[i] + (20.0, 0.0) if jumped else log.gnss[i], GNSS_STD)
            if jumped:
                alarms.append(ekf.alarm)
        errs.append(np.hypot(*(ekf.pose().as_array()[:2] - log.truth[i + 1, :2])))
    errs = np.array(errs)
    assert ekf.counts["gnss rejected"] >= 30 + 45  # the burst (6 s at 5 Hz) and the 10 s after the throw
    assert errs[burst[1] - 1] < 1.0  # the burst did not drag the estimate
    assert alarms[-1]  # and it raised the alarm
    assert ekf.counts["gnss re-acquired"] == 1
    back = lost + int((ekf.config.gnss_recover_s + 5.0) / DT)
    assert errs[lost + 1] > 25.0 and errs[back:].max() < 1.0


def test_predict_only_through_an_outage(log):
    """All sensors silent for 2 s, GNSS silent for 30 s: the filter coasts, its covariance grows, and fixes
    after the outage are accepted again (the gate widened with the covariance)."""
    n = len(log.wheel)
    g0, g1 = n // 3, n // 3 + int(30.0 / DT)
    s0, s1 = g0 + 500, g0 + 600
    ekf = DeadReckoningEKF(EkfConfig(wheelbase=L), Pose2(), speed0=log.wheel[0])
    fusion = SensorFusion(ekf)
    trace, errs = [], []
    for i, t in enumerate(log.t):
        if not s0 <= i < s1:
            fusion.steering(t, log.steer[i])
            fusion.imu(t, log.gyro[i])
            fusion.wheels(t, log.wheel[i])
        else:
            p_before = ekf.pose()
            ekf.predict(DT)  # nothing arrives: the caller predicts only
            moved = np.hypot(ekf.pose().x - p_before.x, ekf.pose().y - p_before.y)
            assert moved == pytest.approx(abs(ekf.speed) * DT, rel=1e-6)  # coasts at the held speed
            fusion.t = t
        if not np.isnan(log.gnss[i, 0]) and not (g0 <= i < g1):
            assert fusion.gnss(t, log.gnss[i], GNSS_STD) or i < g1 + 50 * GNSS_EVERY
        trace.append(np.trace(ekf.pose_covariance()[:2, :2]))
        errs.append(np.hypot(*(ekf.pose().as_array()[:2] - log.truth[i + 1, :2])))
    assert trace[g1 - 1] > 10 * trace[g0 - 1]  # uncertainty grew over the outage
    assert np.all(np.diff(trace[s0:s1]) > 0)  # strictly growing while predicting only
    assert errs[g1 - 1] < 3.0 * np.sqrt(trace[g1 - 1])  # coasting error consistent with its covariance
    assert errs[g1 - 1] < 10.0  # and bounded over 30 s (with a 2 s blackout of every sensor inside)
    assert max(errs[g1 + 250 :]) < 1.0  # re-converged after the outage
    assert ekf.gnss_rejected <= 2


def test_twist_mode_with_and_without_imu(log):
    est_imu, _ = run(log, mode="twist")
    est_odo, _ = run(log, mode="twist_no_imu", config=EkfConfig(odom_turn_scale=1.05))
    raw = raw_odometry(log, log.odom_w)
    e_imu, e_odo, e_raw = (pos_rmse(p, log.truth) for p in (est_imu, est_odo, raw))
    assert e_imu < 0.35 and e_odo < 0.6
    assert e_imu < 0.1 * e_raw and e_odo < 0.2 * e_raw


def test_calibrated_odometry_scales_are_taken_out():
    """An odometry reading 5 % long and turning 0.8 of the truth, with its scales configured, gives the
    true speed and yaw rate."""
    ekf = DeadReckoningEKF(EkfConfig(odom_speed_scale=1.05, odom_turn_scale=0.8, init_speed_std=5.0))
    for _ in range(200):
        ekf.update_speed(2.1)
    assert ekf.speed == pytest.approx(2.0, abs=1e-3)
    assert ekf.odometry_yaw_rate(0.4)[0] == pytest.approx(0.5)
    assert EkfConfig(odometry="skid_steer").slip == 0.3 and EkfConfig().slip == 0.05


def test_absolute_yaw_is_fused_gated_and_reacquired():
    ekf = DeadReckoningEKF(EkfConfig(imu_yaw=True), Pose2(0.0, 0.0, 0.5))
    fusion = SensorFusion(ekf)
    t = 0.0
    for _ in range(50):  # standing, heading 0.6 rad by the IMU
        t += 0.02
        fusion.imu(t, 0.0, yaw=0.6, yaw_var=0.01**2)
    assert ekf.pose().yaw == pytest.approx(0.6, abs=0.01) and ekf.counts["yaw fused"] == 50
    t += 0.02
    first = t
    fusion.imu(t, 0.0, yaw=0.6 + math.radians(40.0), yaw_var=0.01**2)  # a magnetic disturbance
    assert ekf.counts["yaw rejected"] == 1 and ekf.pose().yaw == pytest.approx(0.6, abs=0.01)
    while ekf.counts["yaw re-acquired"] == 0 and t < 30.0:  # the disturbance persists
        t += 0.02
        fusion.imu(t, 0.0, yaw=0.6 + math.radians(40.0), yaw_var=0.01**2)
    assert ekf.config.gnss_recover_s <= t - first < ekf.config.gnss_recover_s + 0.1
    assert ekf.pose().yaw == pytest.approx(0.6 + math.radians(40.0), abs=0.02)
    off = DeadReckoningEKF(EkfConfig(imu_yaw=False))
    SensorFusion(off).imu(0.0, 0.0, yaw=1.0, yaw_var=0.01)
    assert off.pose().yaw == 0.0  # imu_yaw off: the orientation is not used


def test_gnss_fix_in_lonlat_goes_through_the_local_projection(fused):
    from mapping.geo import LocalProjection

    proj = LocalProjection(48.1, 11.5)
    ekf = copy.deepcopy(fused[1])
    p = ekf.pose()
    lon, lat = proj.to_lonlat([[p.x + 20.0, p.y]])[0]
    assert not ekf.update_gnss_lonlat(proj, lat, lon, GNSS_STD)  # the same 20 m jump, in degrees
    lon, lat = proj.to_lonlat([[p.x + 0.2, p.y]])[0]
    assert ekf.update_gnss_lonlat(proj, lat, lon, GNSS_STD)
    assert ekf.pose().x > p.x


def test_jacobian_matches_finite_differences():
    cfg = EkfConfig(wheelbase=L, gnss_lever_arm=(0.3, -0.1))
    for kw in ({"yaw_rate": 0.4}, {"steering": 0.3}):
        x0 = np.array([1.0, 2.0, 0.7, 1.8, 0.03])
        ekf = DeadReckoningEKF(cfg)
        ekf._kf.x = x0.copy()
        ekf.predict(0.1, **kw)
        F = ekf._kf.F
        num = np.zeros((5, 5))
        for j in range(5):
            for sgn in (1, -1):
                e = DeadReckoningEKF(cfg)
                xp = x0.copy()
                xp[j] += sgn * 1e-6
                e._kf.x = xp
                e.predict(0.1, **kw)
                num[:, j] += sgn * e._kf.x / 2e-6
        np.testing.assert_allclose(F, num, atol=1e-6)


HUSKY_IMU = Mount(0.0, -0.3, 0.52, roll=np.pi / 2, pitch=0.0, yaw=-np.pi / 2)  # as the log's authors give it


def test_yaw_rate_in_base_for_the_husky_imu_mount():
    # Mounted rotated +90° about x: the IMU's y axis points up, so base yaw rate = gyro y.
    assert yaw_rate_in_base((0.1, 0.25, -0.3), HUSKY_IMU) == pytest.approx(0.25)
    assert yaw_rate_in_base((0.0, 0.0, 0.2), Mount()) == pytest.approx(0.2)


def test_yaw_in_base_undoes_the_mount():
    """The base turned by 0.7 rad, the IMU on it in the Husky's mount: the IMU's orientation is
    world_R_base · base_R_imu; yaw_in_base gives back 0.7 and the yaw variance from the IMU's axes."""
    from scipy.spatial.transform import Rotation

    world_base = Rotation.from_euler("z", 0.7)
    world_imu = world_base * Rotation.from_matrix(HUSKY_IMU.rotation)
    q = world_imu.as_quat()  # x, y, z, w
    np.testing.assert_allclose(quat_to_matrix(q), world_imu.as_matrix(), atol=1e-12)
    cov = np.diag([0.01, 0.04, 0.09])  # about the IMU's x, y, z: its y axis is the world's vertical
    yaw, var = yaw_in_base(q, HUSKY_IMU, cov.reshape(-1))
    assert wrap_angle(yaw - 0.7) == pytest.approx(0.0, abs=1e-9)
    assert var == pytest.approx(0.04)
    assert yaw_in_base(q, HUSKY_IMU)[1] is None
