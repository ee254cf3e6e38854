"""The localisation of the stack on a log with no ground truth (``spr eval localisation``): the log's own
GNSS fixes, held out from the estimator, are the reference.

Each run replays the whole log through the stack of ``robot.toml`` exactly as ``spr robot run
--backend replay`` does, with the GNSS fixes passed through :class:`WithholdGnss` on their way in:

* **GNSS withheld entirely**: the estimate is dead reckoning; it lives in a frame of its own, so it is
  moved onto the fixes by the rigid 2D fit (rotation and translation, no scale: Kabsch) of its positions
  at the fix times to the fixes, and scored by the RMS distance to them. ``per_100m_m`` is that RMS per
  100 m of odometry distance: the drift rate to compare logs (and the twin) by.
* **every k-th fix held out**, the others fused: the RMS distance of the estimate to the held-out fixes
  at their times (no fit: the estimate is in the map frame the fused fixes define).
* **path length against odometry distance**: the estimated path's length (GNSS withheld) against what
  the odometry says was travelled (∫ |v| dt over the readings the estimator got; the length of the
  odometry's own pose track too, where its messages carry one).

Logs without GNSS get the path length and the end pose only. The estimate is the stack's pose (the
EKF's, unless LiDAR SLAM runs).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

from robot.hal import SensorFrame


def rigid_fit_2d(src, dst, scale: bool = False) -> tuple[np.ndarray, np.ndarray, float]:
    """The rotation (2, 2), translation (2,) and scale (1.0 unless ``scale``) that move the points
    ``src`` (N, 2) onto ``dst`` (N, 2) in the least-squares sense (Kabsch; with ``scale``, Umeyama's
    similarity): ``dst ≈ s R src + t``."""
    from scipy.spatial.transform import Rotation

    a, b = np.asarray(src, dtype=float), np.asarray(dst, dtype=float)
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    a0, b0 = a - ca, b - cb
    pad = np.zeros((len(a), 1))
    rot, _ = Rotation.align_vectors(np.hstack((b0, pad)), np.hstack((a0, pad)))
    R = rot.as_matrix()[:2, :2]
    s = float(np.sum(b0 * (a0 @ R.T)) / np.sum(a0 * a0)) if scale else 1.0
    return R, cb - s * (R @ ca), s


def path_length(xy) -> float:
    """[m] the length of a polyline (N, 2)."""
    p = np.asarray(xy, dtype=float).reshape(-1, 2)
    return float(np.sum(np.hypot(*np.diff(p, axis=0).T))) if len(p) > 1 else 0.0


class WithholdGnss:
    """A robot (the replay) whose GNSS fixes reach the stack only where ``keep(i)`` is True for the
    i-th fix; every fix is recorded, with whether it was given, and so is what the odometry says was
    travelled."""

    def __init__(self, robot, keep: Callable[[int], bool], tire_radius: float) -> None:
        self.inner, self.keep, self.tire_radius = robot, keep, tire_radius
        self.fixes: list[tuple[float, float, float, float, bool]] = []  # t, lat, lon, std, given
        self.odometry_distance = 0.0  # [m] ∫ |v| dt of the odometry the stack got
        self._odom_pose: list[tuple[float, float]] = []
        self._last: tuple[float, float] | None = None  # (stamp, speed) of the last odometry reading

    @property
    def finished(self) -> bool:
        return self.inner.finished

    def clock(self) -> float:
        return self.inner.clock()

    def send(self, cmd) -> None:
        self.inner.send(cmd)

    def sleep_until(self, t: float) -> None:
        self.inner.sleep_until(t)

    def close(self) -> None:
        self.inner.close()

    def _travelled(self, stamp: float, speed: float) -> None:
        if self._last is not None and stamp > self._last[0]:
            self.odometry_distance += abs(self._last[1]) * (stamp - self._last[0])
        self._last = (stamp, speed)

    @property
    def odometry_track_length(self) -> float | None:
        """[m] the length of the odometry's own pose track, where its messages carry one."""
        return path_length(self._odom_pose) if len(self._odom_pose) > 1 else None

    def read(self) -> SensorFrame:
        from robot.kinematics import speed_from_rpm

        frame = self.inner.read()
        if frame.odom is not None:
            self._travelled(frame.odom.stamp, frame.odom.v)
            if frame.odom.pose is not None:
                self._odom_pose.append(frame.odom.pose[:2])
        elif frame.drive is not None:
            d = frame.drive
            self._travelled(d.stamp, speed_from_rpm(d.rpm, d.gear_ratio, self.tire_radius))
        fix = frame.gnss
        if fix is None or fix.quality <= 0:
            return frame
        given = self.keep(len(self.fixes))
        self.fixes.append((fix.stamp, fix.lat, fix.lon, fix.std_m, given))
        return frame if given else dataclasses.replace(frame, gnss=None)


@dataclasses.dataclass
class LogRun:
    """One replay of a log with some fixes withheld: the estimate and what the log held."""

    path: np.ndarray  # (N, 4) t, x, y, yaw of the stack's pose
    fixes: np.ndarray  # (M, 5) t, x, y [m, local], std [m], given (0/1)
    odometry_distance: float
    odometry_track_length: float | None
    summary: dict  # run.json's localisation section


def replay_withholding(config: Path, log: Path, keep: Callable[[int], bool], progress=None) -> LogRun:
    """Replay ``log`` through the stack of ``config`` (to its end) with only the fixes ``keep`` lets in."""
    from mapping.geo import LocalProjection
    from robot.runner import load_run_config, run_stack
    from sim.runs.robot import _replay, _stack, localisation_summary

    cfg = load_run_config(config)
    stack, _ = _stack(cfg, config)
    robot = WithholdGnss(_replay(cfg, log), keep, cfg.robot.geometry.tire_radius)
    try:
        run_stack(robot, stack, cfg.robot.control.dt, progress=progress, until_patrol_done=False)
    finally:
        robot.close()
    snap = stack.snapshot()
    proj = LocalProjection(cfg.origin.lat, cfg.origin.lon)
    fixes = np.zeros((0, 5))
    if robot.fixes:
        f = np.asarray(robot.fixes, dtype=float)
        fixes = np.column_stack((f[:, 0], proj.to_local(f[:, [2, 1]]), f[:, 3], f[:, 4]))
    return LogRun(
        path=snap.path,
        fixes=fixes,
        odometry_distance=robot.odometry_distance,
        odometry_track_length=robot.odometry_track_length,
        summary=localisation_summary(stack, snap, robot.inner, proj),
    )


def at_times(path: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Positions (M, 2) of a path (N, 4: t, x, y, yaw) at times ``t`` (M,), linearly interpolated."""
    return np.column_stack([np.interp(t, path[:, 0], path[:, k]) for k in (1, 2)])


def _stats(d: np.ndarray) -> dict:
    return {
        "rms_m": float(np.sqrt(np.mean(d**2))),
        "p95_m": float(np.percentile(d, 95)),
        "max_m": float(d.max()),
        "n": int(len(d)),
    }


def score_withheld(run: LogRun) -> tuple[dict, np.ndarray | None]:
    """GNSS withheld entirely: the estimate at the fix times fitted rigidly onto the fixes; the scores
    and the fitted estimate (N, 2), or None without fixes."""
    est_len = path_length(run.path[:, 1:3])
    out = {
        "path_length_m": est_len,
        "odometry_distance_m": run.odometry_distance,
        "odometry_track_length_m": run.odometry_track_length,
        "path_over_odometry": est_len / run.odometry_distance if run.odometry_distance > 0 else None,
        "end_pose": _end_pose(run.path),
    }
    inside = run.fixes[(run.fixes[:, 0] >= run.path[0, 0]) & (run.fixes[:, 0] <= run.path[-1, 0])]
    if len(inside) < 3:
        return out | {"fixes": int(len(inside)), "rigid_fit": None}, None
    est = at_times(run.path, inside[:, 0])
    R, t, _ = rigid_fit_2d(est, inside[:, 1:3])
    fitted = est @ R.T + t
    d = np.hypot(*(fitted - inside[:, 1:3]).T)
    fit = _stats(d) | {
        "end_m": float(d[-1]),
        "rotation_deg": math.degrees(math.atan2(R[1, 0], R[0, 0])),
        "per_100m_m": 100.0 * float(np.sqrt(np.mean(d**2))) / run.odometry_distance
        if run.odometry_distance > 0
        else None,
    }
    moved = np.column_stack((run.path[:, 0], run.path[:, 1:3] @ R.T + t))
    return out | {"fixes": int(len(inside)), "rigid_fit": fit}, moved


def score_held_out(run: LogRun) -> dict | None:
    """Every k-th fix held out: distances of the estimate to the held-out fixes at their times."""
    held = run.fixes[(run.fixes[:, 4] == 0) & (run.fixes[:, 0] >= run.path[0, 0])]
    if len(held) == 0:
        return None
    d = np.hypot(*(at_times(run.path, held[:, 0]) - held[:, 1:3]).T)
    return _stats(d) | {"fused": int(np.sum(run.fixes[:, 4] == 1))}


def _end_pose(path: np.ndarray) -> dict:
    t, x, y, yaw = (float(v) for v in path[-1])
    return {"t": t, "x": x, "y": y, "yaw_deg": math.degrees(yaw)}


def evaluate_log(config: Path, log: Path, holdout_every: int = 5, progress=None) -> tuple[dict, dict]:
    """Both runs on ``log`` (see the module doc); returns the scores and the arrays for the plots."""
    withheld = replay_withholding(config, log, lambda i: False, progress)
    scores, fitted = score_withheld(withheld)
    result = {
        "config": str(config),
        "log": str(log),
        "fixes": int(len(withheld.fixes)),
        "gnss_withheld": scores,
        "localisation_gnss_withheld": withheld.summary,
    }
    arrays = {"withheld": withheld, "fitted": fitted}
    if len(withheld.fixes):
        k = holdout_every
        held = replay_withholding(config, log, lambda i: i % k != k - 1, progress)
        result["holdout_every"] = k
        result["held_out"] = score_held_out(held)
        result["localisation_held_out"] = held.summary
        arrays["held"] = held
    else:
        result["holdout_every"] = None
        result["held_out"] = None
    return result, arrays


def plot(path: Path, result: dict, arrays: dict) -> None:
    """``localisation.png``: the fixes and both estimates in the map (left), the distances over time
    (right)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    withheld, fitted, held = arrays["withheld"], arrays["fitted"], arrays.get("held")
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(13, 6))
    f = withheld.fixes
    if len(f):
        ax.plot(f[:, 1], f[:, 2], ".", ms=2, color="0.5", label="GNSS fixes")
    if fitted is not None:
        ax.plot(fitted[:, 1], fitted[:, 2], lw=1.2, label="GNSS withheld (rigid fit onto the fixes)")
    else:
        ax.plot(withheld.path[:, 1], withheld.path[:, 2], lw=1.2, label="estimate (no GNSS in the log)")
    if held is not None:
        k = result["holdout_every"]
        ax.plot(held.path[:, 1], held.path[:, 2], lw=1.0, label=f"every {k}th fix held out, the rest fused")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x east [m]")
    ax.set_ylabel("y north [m]")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    if fitted is not None:
        d = np.hypot(*(at_times(fitted, f[:, 0]) - f[:, 1:3]).T)
        ax2.plot(f[:, 0] - f[0, 0], d, lw=1, label="GNSS withheld: distance to each fix after the fit")
    if held is not None:
        h = held.fixes[held.fixes[:, 4] == 0]
        d = np.hypot(*(at_times(held.path, h[:, 0]) - h[:, 1:3]).T)
        ax2.plot(h[:, 0] - f[0, 0], d, ".", ms=3, label="held out: distance to each held-out fix")
    if len(f):
        ax2.plot(f[:, 0] - f[0, 0], f[:, 3], lw=0.8, color="0.5", label="the receiver's 1σ")
        ax2.set_xlabel("t since the first fix [s]")
        ax2.set_ylabel("[m]")
        ax2.legend(fontsize=8)
        ax2.grid(alpha=0.3)
    else:
        ax2.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
