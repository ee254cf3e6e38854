"""DeadReckoningEKF on simulated bicycle / twist logs, and on a real Husky log (skips where absent)."""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from mapping.ekf import CHI2_2DOF_999, DeadReckoningEKF, EkfConfig, yaw_rate_in_base
from perception.geometry import Mount, Pose2, wrap_angle

L = 0.85  # wheelbase [m]
DT = 0.02  # 50 Hz
GNSS_EVERY = 10  # 5 Hz
GNSS_STD = 0.5


@dataclass
class Log:
    truth: np.ndarray  # (N+1, 3) x, y, yaw at the end of each interval (row 0 = start)
    wheel: np.ndarray  # (N,) measured wheel speed over interval i [m/s]
    steer: np.ndarray  # (N,) measured steering [rad]
    gyro: np.ndarray  # (N,) measured yaw rate [rad/s]
    odom_w: np.ndarray  # (N,) odometry yaw rate (twist mode) [rad/s]
    gnss: np.ndarray  # (N, 2) fix at the end of interval i (NaN where none)
    bias: float


def simulate(rng: np.random.Generator, duration: float = 120.0) -> Log:
    """Rear-axle bicycle, speed 1–2 m/s, weaving steering; noisy sensors, gyro bias, 3 % wheel scale error."""
    n = int(duration / DT)
    t = np.arange(n) * DT
    v = 1.5 + 0.5 * np.sin(2 * np.pi * t / 40.0)
    delta = 0.25 * np.sin(2 * np.pi * t / 25.0) + 0.1 * np.sin(2 * np.pi * t / 7.0)
    w = v * np.tan(delta) / L
    truth = np.zeros((n + 1, 3))
    for i in range(n):
        x, y, yaw = truth[i]
        m = yaw + 0.5 * w[i] * DT
        truth[i + 1] = (x + v[i] * np.cos(m) * DT, y + v[i] * np.sin(m) * DT, yaw + w[i] * DT)
    bias = 0.02
    gnss = np.full((n, 2), np.nan)
    idx = np.arange(GNSS_EVERY - 1, n, GNSS_EVERY)
    gnss[idx] = truth[idx + 1, :2] + rng.normal(0.0, GNSS_STD, (idx.size, 2))
    return Log(
        truth=truth,
        wheel=v * 1.03 + rng.normal(0.0, 0.05, n),
        steer=delta + 0.003 + rng.normal(0.0, 0.01, n),
        gyro=w + bias + rng.normal(0.0, 0.005, n),
        odom_w=w * 1.05 + rng.normal(0.0, 0.03, n),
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


def run_ekf(log: Log, mode: str = "bicycle", use_gnss=lambda i: True, ekf: DeadReckoningEKF | None = None):
    ekf = ekf or DeadReckoningEKF(EkfConfig(wheelbase=L), Pose2(), speed0=log.wheel[0])
    out = np.zeros((len(log.wheel) + 1, 3))
    for i in range(len(log.wheel)):
        if mode == "bicycle":
            ekf.step(DT, log.wheel[i], log.steer[i], log.gyro[i])
        elif mode == "twist":
            ekf.step_twist(DT, log.wheel[i], log.odom_w[i], log.gyro[i])
        else:  # twist without IMU
            ekf.step_twist(DT, log.wheel[i], log.odom_w[i], None)
        if not np.isnan(log.gnss[i, 0]) and use_gnss(i):
            ekf.update_gnss(log.gnss[i], GNSS_STD)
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
    return run_ekf(log)


def test_ekf_with_gnss_beats_raw_odometry(log, fused):
    est, ekf = fused
    raw = raw_odometry(log, log.gyro)
    e_ekf, e_raw = pos_rmse(est, log.truth), pos_rmse(raw, log.truth)
    print(f"bicycle mode: EKF+GNSS RMSE {e_ekf:.3f} m, raw odometry {e_raw:.3f} m")
    assert e_ekf < 0.35
    assert e_ekf < 0.1 * e_raw
    assert abs(ekf.gyro_bias - log.bias) < 0.005
    assert ekf.gnss_rejected <= 2 and not ekf.alarm  # 0.1 % false-rejection rate expected


def test_ekf_without_gnss_beats_raw_odometry_by_estimating_the_gyro_bias(log):
    est, ekf = run_ekf(log, use_gnss=lambda i: False)
    raw = raw_odometry(log, log.gyro)
    e_ekf, e_raw = pos_rmse(est, log.truth), pos_rmse(raw, log.truth)
    print(f"bicycle mode, no GNSS: EKF RMSE {e_ekf:.3f} m, raw odometry {e_raw:.3f} m")
    assert e_ekf < 0.5 * e_raw
    assert abs(ekf.gyro_bias - log.bias) < 0.01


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


def test_sustained_rejections_raise_the_alarm(log):
    offset = 20.0
    jumped = lambda i: i > len(log.wheel) // 2  # noqa: E731  second half: multipath 20 m off
    ekf = DeadReckoningEKF(EkfConfig(wheelbase=L), Pose2(), speed0=log.wheel[0])
    alarms, fixes = [], 0
    for i in range(len(log.wheel)):
        ekf.step(DT, log.wheel[i], log.steer[i], log.gyro[i])
        if not np.isnan(log.gnss[i, 0]):
            z = log.gnss[i] + (offset, 0.0) if jumped(i) else log.gnss[i]
            ekf.update_gnss(z, GNSS_STD)
            fixes += 1
            alarms.append((jumped(i), ekf.alarm))
    assert not any(a for j, a in alarms if not j)  # no alarm on good data
    assert all(a for j, a in alarms[-50:])  # alarm held while rejections continue
    assert ekf.gnss_rejected >= 0.45 * fixes
    e = np.hypot(*(np.array([ekf.pose().x, ekf.pose().y]) - log.truth[-1, :2]))
    assert e < 3.0  # the jumped fixes did not drag the estimate away


def test_predict_only_through_an_outage(log):
    """All sensors silent for 2 s, GNSS silent for 30 s: the filter coasts, its covariance grows, and fixes
    after the outage are accepted again (the gate widened with the covariance)."""
    n = len(log.wheel)
    g0, g1 = n // 3, n // 3 + int(30.0 / DT)
    s0, s1 = g0 + 500, g0 + 600
    ekf = DeadReckoningEKF(EkfConfig(wheelbase=L), Pose2(), speed0=log.wheel[0])
    trace, errs = [], []
    for i in range(n):
        if s0 <= i < s1:
            p_before = ekf.pose()
            ekf.step(DT, None, None, None)
            moved = np.hypot(ekf.pose().x - p_before.x, ekf.pose().y - p_before.y)
            assert moved == pytest.approx(abs(ekf.speed) * DT, rel=1e-6)  # coasts at the held speed
        else:
            ekf.step(DT, log.wheel[i], log.steer[i], log.gyro[i])
        if not np.isnan(log.gnss[i, 0]) and not (g0 <= i < g1):
            assert ekf.update_gnss(log.gnss[i], GNSS_STD) or i < g1 + 50 * GNSS_EVERY
        trace.append(np.trace(ekf.pose_covariance()[:2, :2]))
        errs.append(np.hypot(*(ekf.pose().as_array()[:2] - log.truth[i + 1, :2])))
    assert trace[g1 - 1] > 10 * trace[g0 - 1]  # uncertainty grew over the outage
    assert np.all(np.diff(trace[s0:s1]) > 0)  # strictly growing while predicting only
    assert errs[g1 - 1] < 3.0 * np.sqrt(trace[g1 - 1])  # coasting error consistent with its covariance
    assert errs[g1 - 1] < 10.0  # and bounded over 30 s (with a 2 s blackout of every sensor inside)
    assert max(errs[g1 + 250 :]) < 1.0  # re-converged after the outage
    assert ekf.gnss_rejected <= 2


def test_twist_mode_with_and_without_imu(log):
    est_imu, _ekf = run_ekf(log, mode="twist")
    est_odo, _ = run_ekf(log, mode="twist_no_imu")
    raw = raw_odometry(log, log.odom_w)
    e_imu, e_odo, e_raw = (pos_rmse(p, log.truth) for p in (est_imu, est_odo, raw))
    print(f"twist mode: EKF+IMU+GNSS {e_imu:.3f} m, EKF+GNSS {e_odo:.3f} m, raw twist odometry {e_raw:.3f} m")
    assert e_imu < 0.35 and e_odo < 0.6
    assert e_imu < 0.1 * e_raw and e_odo < 0.2 * e_raw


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


def test_yaw_rate_in_base_for_the_husky_imu_mount():
    mount = Mount(0.0, -0.3, 0.52, roll=np.pi / 2, pitch=0.0, yaw=-np.pi / 2)
    # Mounted rotated +90° about x: the IMU's y axis points up, so base yaw rate = gyro y.
    assert yaw_rate_in_base((0.1, 0.25, -0.3), mount) == pytest.approx(0.25)
    assert yaw_rate_in_base((0.0, 0.0, 0.2), Mount()) == pytest.approx(0.2)


# --------------------------------------------------------------------------- real log (Husky, rosbag1)
BAG = Path(__file__).resolve().parents[3] / "shared" / "realdata" / "robot_localization_test1_husky.bag"
HUSKY_EKF = EkfConfig(gnss_std_scale=2.0, position_walk=0.1, yaw_walk=0.02)  # skid-steer slip; see report
# base_link → imu_link, as the log's authors give it
HUSKY_IMU = Mount(0.0, -0.3, 0.52, roll=np.pi / 2, pitch=0.0, yaw=-np.pi / 2)


def read_husky_bag(path: Path):
    """(imu, odom, fix) arrays by header stamp [s]: imu (t, base yaw rate); odom (t, v, w, x, y, yaw);
    fix (t, lat, lon, std)."""
    from rosbags.rosbag1 import Reader
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    imu, odom, fix = [], [], []
    with Reader(path) as reader:
        for conn, _, raw in reader.messages():
            m = ts.deserialize_ros1(raw, conn.msgtype)
            t = m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec
            if conn.topic == "/imu/data":
                g = m.angular_velocity
                imu.append((t, yaw_rate_in_base((g.x, g.y, g.z), HUSKY_IMU)))
            elif conn.topic == "/husky_velocity_controller/odom":
                q = m.pose.pose.orientation
                yaw = np.arctan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y**2 + q.z**2))
                p = m.pose.pose.position
                odom.append((t, m.twist.twist.linear.x, m.twist.twist.angular.z, p.x, p.y, yaw))
            elif conn.topic == "/fix" and m.status.status >= 0:
                fix.append((t, m.latitude, m.longitude, float(np.sqrt(m.position_covariance[0]))))
    return (np.array(a)[np.argsort(np.array(a)[:, 0])] for a in (imu, odom, fix))


def replay(imu, odom, fix_xy, fix_t, fix_std, pose0, use_fix, cfg=None):
    """Step the EKF at every odometry sample and fix time with the latest odometry twist and the IMU yaw
    rate averaged over the step (from the integral of the 30 Hz samples); fuse the selected fixes.
    Returns the EKF and its pose at every fix time (N, 3)."""
    ekf = DeadReckoningEKF(cfg or HUSKY_EKF, pose0, speed0=odom[0, 1])
    ekf.reset(pose0, odom[0, 1], pose_std=(1.0, 0.05))
    yaw_int = np.concatenate(([0.0], np.cumsum(imu[:-1, 1] * np.diff(imu[:, 0]))))  # ∫ yaw rate dt [rad]
    events = sorted([(t, 0, i) for i, t in enumerate(odom[:, 0])] + [(t, 1, i) for i, t in enumerate(fix_t)])
    t_prev, at_fix = max(imu[0, 0], odom[0, 0]), np.zeros((len(fix_t), 3))
    for t, kind, i in events:
        if t <= t_prev:
            if kind == 1:
                at_fix[i] = ekf.pose().as_array()
            continue
        k = max(np.searchsorted(odom[:, 0], t) - 1, 0)
        g = (np.interp(t, imu[:, 0], yaw_int) - np.interp(t_prev, imu[:, 0], yaw_int)) / (t - t_prev)
        ekf.step_twist(t - t_prev, odom[k, 1], odom[k, 2], g)
        t_prev = t
        if kind == 1:
            if use_fix[i]:
                ekf.update_gnss(fix_xy[i], fix_std[i])
            at_fix[i] = ekf.pose().as_array()
    return ekf, at_fix


@pytest.mark.skipif(not BAG.exists(), reason=f"real log {BAG} absent (../shared/realdata not mounted)")
def test_husky_log_ekf_with_gnss_vs_odometry():
    from mapping.geo import LocalProjection

    imu, odom, fix = read_husky_bag(BAG)
    proj = LocalProjection(float(fix[0, 1]), float(fix[0, 2]))  # geo.py needs floats (np.float64 repr)
    xy = proj.to_local(fix[:, [2, 1]])
    # Initial heading: align the odometry track with the GNSS track over the first >= 8 m travelled.
    j = int(np.argmax(np.hypot(*(xy - xy[0]).T) >= 8.0))
    t0, t1 = fix[0, 0], fix[j, 0]
    o0, o1 = (odom[max(np.searchsorted(odom[:, 0], t) - 1, 0)] for t in (t0, t1))
    dir_gnss = np.arctan2(*(xy[j] - xy[0])[::-1])
    dir_odom = np.arctan2(o1[4] - o0[4], o1[3] - o0[3])
    pose0 = Pose2(xy[0, 0], xy[0, 1], wrap_angle(dir_gnss - dir_odom + o0[5]))
    imu, odom = imu[imu[:, 0] >= t0], odom[odom[:, 0] >= t0 - 0.2]

    # Odometry alone: the robot's own odometry pose, moved onto the same start.
    p_odo = np.array([Pose2(*o0[3:]).inverse().compose(Pose2(*o[3:])).as_array() for o in odom])
    p_odo = np.array([pose0.compose(Pose2(*p)).as_array() for p in p_odo])
    odo_at_fix = p_odo[np.clip(np.searchsorted(odom[:, 0], fix[:, 0]) - 1, 0, None)]

    n = len(fix)
    every = np.ones(n, bool)
    held = np.arange(n) % 2 == 1  # hold out every other fix for evaluation
    tail = fix[:, 0] > fix[-1, 0] - 60.0  # or the last 60 s (a GNSS outage)
    ekf_all, at_all = replay(imu, odom, xy, fix[:, 0], fix[:, 3], pose0, every)
    _, at_half = replay(imu, odom, xy, fix[:, 0], fix[:, 3], pose0, ~held)
    _, at_tail = replay(imu, odom, xy, fix[:, 0], fix[:, 3], pose0, ~tail)
    _, at_none = replay(imu, odom, xy, fix[:, 0], fix[:, 3], pose0, np.zeros(n, bool))

    def d(a, mask=slice(None)):
        return np.hypot(*(a[mask, :2] - xy[mask]).T)

    final_odo, final_ekf = d(odo_at_fix)[-1], d(at_all)[-1]
    rms = lambda e: float(np.sqrt(np.mean(e**2)))  # noqa: E731
    held_odo, held_ekf, held_imu = rms(d(odo_at_fix, held)), rms(d(at_half, held)), rms(d(at_none, held))
    tail_odo, tail_ekf = d(odo_at_fix)[-1], d(at_tail)[-1]
    print(
        f"\nHusky {fix[-1, 0] - fix[0, 0]:.0f} s, {n} fixes: final distance to last fix: "
        f"odometry {final_odo:.2f} m,"
        f" EKF+GNSS {final_ekf:.2f} m; held-out fixes RMS: odometry {held_odo:.2f} m, EKF odom+IMU (no GNSS)"
        f" {held_imu:.2f} m, EKF+half GNSS {held_ekf:.2f} m; after a 60 s GNSS outage at the end: odometry"
        f" {tail_odo:.2f} m, EKF {tail_ekf:.2f} m; rejected {ekf_all.gnss_rejected}/{n}, "
        f"alarm {ekf_all.alarm}"
    )
    assert final_ekf < 5.0 and final_ekf < 0.5 * final_odo
    assert held_ekf < 0.5 * held_odo
    assert tail_ekf < tail_odo
    assert ekf_all.gnss_rejected < 0.1 * n and not ekf_all.alarm
