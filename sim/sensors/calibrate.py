"""The twin's sensor noise fitted from a robot's log (``spr calibrate sensors``).

The log is read through the replay backend with the topic map and mounts of ``robot.toml``; the IMU's
yaw rate is taken about ``base_link`` z (through its mount). What is fitted, and from what:

* **gyro** (still segments: odometry speed and yaw rate below the EKF's ``still_speed`` and
  ``still_yaw_rate`` for at least ``min_still`` seconds): the white noise per sample (the pooled standard
  deviation about each segment's mean) and its density; the bias (the segments' mean, weighted by their
  samples: the turn-on bias); the bias random walk from how the segments' means differ beyond their
  noise, over the time between them (needs two segments; else not observable, and an upper bound
  from one segment's mean is reported);
* **odometry scale and slip** (dead reckoning on the odometry's speed and the bias-corrected gyro, fitted
  onto the GNSS fixes by a similarity transform): the speed scale is one over the fit's scale; the
  slip is the spread of the scale over windows of ``slip_window`` seconds beyond what the fixes' noise
  explains (a scale error that wanders); the odometry's yaw rate against the gyro's (the turn scale of
  a skid-steer and the spread about it, the turn slip; its offset when it reads straight);
* **GNSS** (the fixes against that dead reckoning, fitted rigidly onto the fixes in windows of
  ``gnss_window`` seconds around each): the white noise from the fixes' second differences, the slow
  bias (the spread of the residual) and its correlation time (where the residual's autocorrelation
  falls to 1/e), multipath jumps (residual steps beyond five white-noise sigmas), outages (gaps of more
  than three fix periods: their rate and mean length).

:func:`noise_toml` writes the twin's sections (``[robot.sensors.imu]``, ``[robot.sensors.encoders]``,
``[robot.sensors.gnss]``, the fields :mod:`sim.sensors.proprio` reads, at the log's sensor rates) and,
commented, what the robot's own ``[stack.localisation.ekf]`` can take from the same fit.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from pathlib import Path

import numpy as np

MIN_STILL_S = 2.0  # [s] shortest still segment the gyro is read on
SLIP_WINDOW_S = 60.0  # [s] windows over which the odometry's scale is compared with GNSS
MIN_SLIP_WINDOWS = 5  # fewer near-straight windows than this: the slip is not fitted
GNSS_WINDOW_S = 60.0  # [s] dead reckoning fitted onto the fixes within this window around each fix


@dataclasses.dataclass
class LogReadings:
    """What the log holds for calibration, in stamp order (each array one row per reading)."""

    imu: np.ndarray  # (N, 2) t [s], yaw rate about base_link z [rad/s]
    odom: np.ndarray  # (M, 3) t, forward speed [m/s], yaw rate [rad/s]
    gnss: np.ndarray  # (K, 4) t, x, y [m, local ENU at the first fix], receiver 1σ [m]
    imu_rate_hz: float
    gnss_rate_hz: float


def read_log(config: Path, log: Path) -> LogReadings:
    """The IMU, odometry and GNSS readings of ``log`` through the replay backend of ``config``; wheel
    encoders (a robot with a steering encoder) stand in for the odometry's speed, with a yaw rate from
    the bicycle model."""
    import warnings

    from mapping.ekf import yaw_rate_in_base
    from mapping.geo import LocalProjection
    from robot.config import ConfigError
    from robot.kinematics import speed_from_rpm
    from robot.replay import ReplayRobot
    from robot.runner import load_run_config, replay_config

    cfg = load_run_config(config)
    g = cfg.robot.geometry
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        robot = ReplayRobot(replay_config(cfg), log)
    imu, odom, fixes = [], [], []
    steer = 0.0
    try:
        t = robot.clock()
        while not robot.finished:
            t += 1.0
            robot.sleep_until(t)
            while True:  # everything up to t: one reading per field and read
                f = robot.read()
                if all(getattr(f, k) is None for k in ("imu", "odom", "drive", "steering", "gnss")):
                    break
                if f.imu is not None:
                    imu.append((f.imu.stamp, yaw_rate_in_base(f.imu.gyro, f.imu.mount)))
                if f.steering is not None:
                    steer = f.steering.angle
                if f.odom is not None:
                    odom.append((f.odom.stamp, f.odom.v, f.odom.yaw_rate))
                elif f.drive is not None:
                    v = speed_from_rpm(f.drive.rpm, f.drive.gear_ratio, g.tire_radius)
                    odom.append((f.drive.stamp, v, v * math.tan(steer) / g.wheelbase))
                if f.gnss is not None and f.gnss.quality > 0:
                    fixes.append((f.gnss.stamp, f.gnss.lat, f.gnss.lon, f.gnss.std_m))
    finally:
        robot.close()
    if len(imu) < 10 or len(odom) < 10:
        raise ConfigError(
            f"{log}: {len(imu)} IMU and {len(odom)} odometry readings with the topic map of {config}; "
            "calibration needs both"
        )

    def sort(rows, n):
        a = np.asarray(rows, dtype=float).reshape(-1, n)
        return a[np.argsort(a[:, 0], kind="stable")]

    imu_a, odom_a, fix_a = sort(imu, 2), sort(odom, 3), sort(fixes, 4)
    gnss = np.zeros((0, 4))
    if len(fix_a):
        proj = LocalProjection(float(fix_a[0, 1]), float(fix_a[0, 2]))
        gnss = np.column_stack((fix_a[:, 0], proj.to_local(fix_a[:, [2, 1]]), fix_a[:, 3]))

    def rate(t):
        return 1.0 / float(np.median(np.diff(t))) if len(t) > 1 else 0.0

    return LogReadings(imu_a, odom_a, gnss, rate(imu_a[:, 0]), rate(gnss[:, 0]) if len(gnss) else 0.0)


def still_segments(r: LogReadings, still_speed: float, still_yaw_rate: float, min_still: float):
    """(start, end) [s] of the stretches where the odometry says the robot stands still."""
    t, v, w = r.odom.T
    still = (np.abs(v) < still_speed) & (np.abs(w) < still_yaw_rate)
    edges = np.flatnonzero(np.diff(np.r_[0, still.astype(int), 0]))
    out = []
    for a, b in zip(edges[::2], edges[1::2]):
        t0, t1 = t[a], t[b - 1]
        if t1 - t0 >= min_still:
            out.append((float(t0), float(t1)))
    return out


def fit_gyro(r: LogReadings, segments) -> dict:
    """Gyro white noise, bias and bias random walk from the still segments (module doc)."""
    out: dict = {"still_segments": [[a, b] for a, b in segments], "rate_hz": r.imu_rate_hz}
    groups = []
    for a, b in segments:
        m = (r.imu[:, 0] >= a) & (r.imu[:, 0] <= b)
        if m.sum() >= 10:
            groups.append((0.5 * (a + b), r.imu[m, 1]))
    if not groups:
        return out | {"noise_std": None, "bias": None, "bias_walk": None, "why": "no still segment"}
    dev = np.concatenate([g - g.mean() for _, g in groups])
    n = sum(len(g) for _, g in groups)
    sigma = float(np.sqrt(np.sum(dev**2) / (n - len(groups))))
    means = np.array([g.mean() for _, g in groups])
    counts = np.array([len(g) for _, g in groups])
    out |= {
        "noise_std": sigma,
        "noise_density": sigma / math.sqrt(r.imu_rate_hz),
        "bias": float(np.sum(means * counts) / counts.sum()),
        "segment_bias": means.tolist(),
    }
    if len(groups) < 2:
        # one segment: its mean is known to sigma/sqrt(n); a walk of w would have moved it by about
        # w sqrt(T) over the log's length T, which the log cannot show
        return out | {"bias_walk": None, "why": "one still segment: the bias random walk is not observable"}
    steps = []
    for (ta, ga), (tb, gb) in itertools.pairwise(groups):
        excess = (gb.mean() - ga.mean()) ** 2 - sigma**2 * (1 / len(ga) + 1 / len(gb))
        steps.append(excess / (tb - ta))
    return out | {"bias_walk": math.sqrt(max(0.0, float(np.mean(steps))))}


def dead_reckon(r: LogReadings, bias: float, times: np.ndarray) -> np.ndarray:
    """Positions (len(times), 2) and headings of dead reckoning on the odometry's speed and the gyro
    (less ``bias``), from (0, 0, 0) at the first IMU reading: (x, y, yaw) per time."""
    t = r.imu[:, 0]
    w = r.imu[:, 1] - bias
    v = np.interp(t, r.odom[:, 0], r.odom[:, 1])
    dt = np.diff(t)
    yaw = np.r_[0.0, np.cumsum(w[:-1] * dt)]
    mid = yaw[:-1] + 0.5 * w[:-1] * dt
    xy = np.vstack(
        (
            [0.0, 0.0],
            np.cumsum(np.column_stack((v[:-1] * np.cos(mid), v[:-1] * np.sin(mid))) * dt[:, None], axis=0),
        )
    )
    return np.column_stack(
        (np.interp(times, t, xy[:, 0]), np.interp(times, t, xy[:, 1]), np.interp(times, t, yaw))
    )


def fit_odometry(r: LogReadings, bias: float, slip_window: float, gnss: dict) -> dict:
    """Odometry speed scale and slip against GNSS; its yaw rate against the gyro (module doc)."""
    from sim.eval.localisation import rigid_fit_2d

    out: dict = {}
    # the yaw rate: the gyro averaged over each odometry interval against the odometry's
    t_o = r.odom[:, 0]
    cum = np.r_[0.0, np.cumsum((r.imu[1:, 0] - r.imu[:-1, 0]) * (r.imu[:-1, 1] - bias))]
    ang = np.interp(t_o, r.imu[:, 0], cum)
    dt = np.diff(t_o)
    ok = dt > 0
    g = np.diff(ang)[ok] / dt[ok]
    w = r.odom[1:, 2][ok]
    turning = np.abs(g) > 0.05
    if turning.sum() >= 10:
        k = float(np.sum(w[turning] * g[turning]) / np.sum(g[turning] ** 2))
        rel = (w[turning] - k * g[turning]) / np.abs(g[turning])
        out |= {"turn_scale": k, "turn_slip": float(np.std(rel))}
    straight = (np.abs(g) < 0.01) & (np.abs(r.odom[1:, 1][ok]) > 0.2)
    if straight.sum() >= 10:
        out["straight_yaw_rate_offset"] = float(np.mean(w[straight] - g[straight]))
    if len(r.gnss) < 10:
        return out | {"speed_scale": None, "why": "no GNSS: the odometry's scale is not observable"}
    inside = r.gnss[(r.gnss[:, 0] >= r.imu[0, 0]) & (r.gnss[:, 0] <= r.imu[-1, 0])]
    dr = dead_reckon(r, bias, inside[:, 0])
    _, _, s = rigid_fit_2d(dr[:, :2], inside[:, 1:3], scale=True)
    out["speed_scale"] = 1.0 / s
    # the scale over windows: odometry distance against the fixes' displacement, on near-straight windows
    ratios, weights = [], []
    t0 = inside[0, 0]
    while t0 + slip_window <= inside[-1, 0]:
        m = (inside[:, 0] >= t0) & (inside[:, 0] <= t0 + slip_window)
        i, j = np.flatnonzero(m)[[0, -1]]
        d_odo = float(np.hypot(*(dr[j, :2] - dr[i, :2]))) / out["speed_scale"]
        d_gnss = float(np.hypot(*(inside[j, 1:3] - inside[i, 1:3])))
        turn = abs(dr[j, 2] - dr[i, 2])
        if d_gnss > 5.0 and turn < 0.2:
            ratios.append(d_odo / d_gnss)
            weights.append(d_gnss)
        t0 += slip_window
    if len(ratios) >= MIN_SLIP_WINDOWS and "noise_std" in gnss:
        # what the fixes' own errors put into a window's ratio: both ends' white noise and slow bias (the
        # bias decorrelated over the window as its correlation time says)
        tau = gnss["bias_tau"] or gnss["bias_tau_bound"]
        ends = gnss["noise_std"] ** 2 + gnss["bias_std"] ** 2 * (1.0 - math.exp(-slip_window / tau))
        gnss_var = 2.0 * ends / float(np.mean(weights)) ** 2
        spread = float(np.var(ratios))
        out |= {
            "slip_std": math.sqrt(max(0.0, spread - gnss_var)),
            "slip_tau": slip_window,
            "slip_windows": len(ratios),
            "slip_resolved": bool(spread > gnss_var),
        }
    return out


def fit_gnss(r: LogReadings, bias: float, window: float) -> dict:
    """GNSS white noise, slow bias, multipath and outages (module doc)."""
    from sim.eval.localisation import rigid_fit_2d

    f = r.gnss
    if len(f) < 10:
        return {"fixes": int(len(f)), "why": "too few GNSS fixes"}
    period = float(np.median(np.diff(f[:, 0])))
    d2 = f[2:, 1:3] - 2 * f[1:-1, 1:3] + f[:-2, 1:3]
    white = float(1.4826 * np.median(np.abs(d2 - np.median(d2, axis=0))) / math.sqrt(6.0))
    dr = dead_reckon(r, bias, f[:, 0])
    res = np.zeros((len(f), 2))
    for k in range(len(f)):
        m = np.abs(f[:, 0] - f[k, 0]) <= 0.5 * window
        R, t, _ = rigid_fit_2d(dr[m, :2], f[m, 1:3])
        res[k] = f[k, 1:3] - (R @ dr[k, :2] + t)
    res -= res.mean(axis=0)
    bias_std = float(np.sqrt(np.mean(np.sum(res**2, axis=1)) / 2.0))
    # correlation time: the lag where the autocorrelation of the residual (both axes) falls below 1/e
    tau = None
    acf0 = float(np.mean(np.sum(res**2, axis=1)))
    for lag in range(1, len(f) // 2):
        if float(np.mean(np.sum(res[lag:] * res[:-lag], axis=1))) < acf0 / math.e:
            tau = lag * period
            break
    steps = np.hypot(*np.diff(res, axis=0).T)
    jumps = steps > 5.0 * math.sqrt(2.0) * max(white, 1e-3)
    gaps = np.diff(f[:, 0])
    out_gaps = gaps[gaps > 3.0 * period]
    hours = (f[-1, 0] - f[0, 0]) / 3600.0
    return {
        "fixes": int(len(f)),
        "rate_hz": 1.0 / period,
        "receiver_std_median": float(np.median(f[:, 3])),
        "noise_std": white,
        "bias_std": bias_std,
        "bias_tau": tau,
        "bias_tau_bound": 0.5 * window,
        "multipath_prob": float(jumps.mean()),
        "multipath_jump": float(np.median(steps[jumps])) if jumps.any() else None,
        "outages": int(len(out_gaps)),
        "outage_rate_per_h": float(len(out_gaps) / hours) if hours > 0 else 0.0,
        "outage_mean_s": float(out_gaps.mean()) if len(out_gaps) else None,
    }


def calibrate(
    config: Path,
    log: Path,
    min_still: float = MIN_STILL_S,
    slip_window: float = SLIP_WINDOW_S,
    gnss_window: float = GNSS_WINDOW_S,
) -> dict:
    """Every fit of the module doc on ``log``, as plain data."""
    from robot.runner import load_run_config

    ekf = load_run_config(config).stack.localisation.ekf
    r = read_log(config, log)
    segments = still_segments(r, ekf.still_speed, ekf.still_yaw_rate, min_still)
    gyro = fit_gyro(r, segments)
    bias = gyro.get("bias") or 0.0
    span = float(r.odom[-1, 0] - r.odom[0, 0])
    gnss = fit_gnss(r, bias, gnss_window)
    return {
        "config": str(config),
        "log": str(log),
        "duration_s": span,
        "readings": {"imu": int(len(r.imu)), "odometry": int(len(r.odom)), "gnss": int(len(r.gnss))},
        "gyro": gyro,
        "odometry": fit_odometry(r, bias, slip_window, gnss),
        "gnss": gnss,
    }


def _fmt(x: float) -> str:
    return f"{x:.3g}" if abs(x) < 1e-2 or abs(x) >= 1e3 else f"{x:.4f}".rstrip("0").rstrip(".")


def twin_rate(rate_hz: float) -> float:
    """[Hz] the sensor rate the twin can run nearest to ``rate_hz``: a period of whole milliseconds (the
    twin's physics step)."""
    return 1000.0 / max(1, round(1000.0 / rate_hz))


def noise_toml(fit: dict) -> str:
    """The twin's noise sections from :func:`calibrate`'s result (fields that could not be fitted are
    left out: the twin keeps its defaults for them), and the estimator's calibration as comments. The
    rates are the log's, rounded to periods of whole milliseconds; the gyro's noise per sample follows
    its density to that rate."""
    g, o, n = fit["gyro"], fit["odometry"], fit["gnss"]
    lines = [
        f"# Sensor noise fitted from {Path(fit['log']).name} ({fit['duration_s']:.0f} s) by",
        f"#   spr calibrate sensors --config {fit['config']} --log {fit['log']}",
        "# The twin's sensors (sim/sensors/proprio.py) read these sections as they are.",
        "",
        "[robot.sensors.imu]",
    ]
    if g.get("noise_std") is not None:
        rate = twin_rate(g["rate_hz"])
        lines += [
            f"rate_hz = {rate!r}    # [Hz] a period of whole milliseconds",
            f"gyro_noise_std = {_fmt(g['noise_density'] * math.sqrt(rate))}    # [rad/s] per sample "
            f"({_fmt(g['noise_density'])} rad/s/sqrt(Hz))",
            f"gyro_bias_std = {_fmt(abs(g['bias']))}    # [rad/s] as large as the turn-on bias found",
        ]
    if g.get("bias_walk") is not None:
        lines.append(f"gyro_bias_walk = {_fmt(g['bias_walk'])}    # [rad/s/sqrt(s)]")
    lines += ["", "[robot.sensors.encoders]"]
    if o.get("speed_scale") is not None:
        lines.append(f"speed_scale = {_fmt(o['speed_scale'])}    # odometry distance per true distance")
    if o.get("slip_resolved"):
        lines += [f"slip_std = {_fmt(o['slip_std'])}", f"slip_tau = {_fmt(o['slip_tau'])}    # [s]"]
    if "noise_std" in n:
        lines += [
            "",
            "[robot.sensors.gnss]",
            f"rate_hz = {twin_rate(n['rate_hz'])!r}",
            f"noise_std = {_fmt(n['noise_std'])}    # [m] white, fix to fix",
            f"bias_std = {_fmt(n['bias_std'])}    # [m] the slow wander",
        ]
        if n["bias_tau"] is not None:
            lines.append(f"bias_tau = {_fmt(n['bias_tau'])}    # [s]")
        lines.append(f"multipath_prob = {_fmt(n['multipath_prob'])}")
        if n["multipath_jump"] is not None:
            lines.append(f"multipath_jump = {_fmt(n['multipath_jump'])}    # [m]")
        lines.append(f"outage_rate_per_h = {_fmt(n['outage_rate_per_h'])}")
        if n["outage_mean_s"] is not None:
            lines.append(f"outage_mean_s = {_fmt(n['outage_mean_s'])}    # [s]")
    lines += [
        "",
        "# The robot's own estimator, from the same fit ([stack.localisation.ekf] of its robot.toml):",
    ]
    for key, value in (
        ("odom_speed_scale", o.get("speed_scale")),
        ("odom_turn_scale", o.get("turn_scale")),
        ("turn_slip", o.get("turn_slip")),
        ("gyro_std", g.get("noise_std")),
        ("gyro_bias0", g.get("bias")),
        ("gyro_bias_walk", g.get("bias_walk")),
    ):
        if value is not None:
            lines.append(f"# {key} = {_fmt(value)}")
    return "\n".join(lines) + "\n"
