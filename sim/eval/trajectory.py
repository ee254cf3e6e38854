"""Trajectories as files other tools read: the TUM format (evo, the TUM RGB-D benchmark tools).

A TUM file has one pose per line, ``timestamp tx ty tz qx qy qz qw`` ([s], [m], a unit quaternion),
``#`` starting a comment. A planar pose (x, y, yaw) is written with z = 0 and the rotation about z alone.
:func:`resample` is the one way the scores compare two trajectories: the estimate interpolated at the
true trajectory's times (yaw unwrapped); ``trajectory_est.tum`` is written at those times, so a tool that
associates poses by time stamp sees the same pairs the ATE in ``metrics.json`` was computed on.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

TIME_DECIMALS = 6  # [s] µs: the sim's clock is on a 1 ms grid, a robot's on ns


def resample(t_src, xyyaw, t) -> tuple[np.ndarray, np.ndarray]:
    """The (N, 3) trajectory ``xyyaw`` at times ``t_src`` [s], linearly interpolated at those of ``t``
    that lie inside ``t_src``'s span (yaw unwrapped first, so it interpolates across ±π; the result is
    not wrapped back). Returns (the times used, (M, 3) poses)."""
    ts, tq = np.asarray(t_src, float), np.asarray(t, float)
    xyyaw = np.asarray(xyyaw, float).reshape(-1, 3)
    if not len(ts):
        return tq[:0], np.zeros((0, 3))
    tq = tq[(tq >= ts[0]) & (tq <= ts[-1])]
    yaw = np.unwrap(xyyaw[:, 2])
    return tq, np.column_stack(
        [np.interp(tq, ts, xyyaw[:, 0]), np.interp(tq, ts, xyyaw[:, 1]), np.interp(tq, ts, yaw)]
    )


def tum_text(t, xyyaw, comment: str = "") -> str:
    """Planar poses (N, 3) at times ``t`` (N,) [s] as TUM lines, with ``comment`` lines on top."""
    t = np.asarray(t, float)
    p = np.asarray(xyyaw, float).reshape(-1, 3)
    if len(t) != len(p):
        raise ValueError(f"tum_text: {len(t)} times for {len(p)} poses")
    head = "".join(f"# {line}\n" for line in comment.splitlines())
    head += "# timestamp tx ty tz qx qy qz qw\n"
    half = 0.5 * p[:, 2]
    rows = np.column_stack([t, p[:, 0], p[:, 1], np.zeros(len(p)), np.zeros(len(p)), np.zeros(len(p))])
    rows = np.column_stack([rows, np.sin(half), np.cos(half)])
    buf = io.StringIO()
    np.savetxt(buf, rows, fmt=[f"%.{TIME_DECIMALS}f"] + ["%.6f"] * 7)
    return head + buf.getvalue()


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """A TUM file → (times (N,) [s], (N, 3) x, y, yaw [m, m, rad]); yaw from the quaternion's rotation
    about z (a planar trajectory's)."""
    a = np.loadtxt(path, comments="#", ndmin=2)
    if a.size == 0:
        return np.zeros(0), np.zeros((0, 3))
    if a.shape[1] != 8:
        raise ValueError(f"{path}: a TUM file has 8 columns, this one {a.shape[1]}")
    qx, qy, qz, qw = a[:, 4], a[:, 5], a[:, 6], a[:, 7]
    yaw = np.arctan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy**2 + qz**2))
    return a[:, 0], np.column_stack([a[:, 1], a[:, 2], yaw])
