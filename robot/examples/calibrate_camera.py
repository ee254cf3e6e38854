"""Camera extrinsics from a checkerboard lying on the ground (docs/deployment.md, "Calibration").

Lay a flat checkerboard on level ground in view of the camera and measure, in ``base_link`` (rear-axle
centre on the ground, x forward, y left), where its first inner corner is and which way its rows run.
Then::

    python robot/examples/calibrate_camera.py --config robot.toml --camera left --image left.png \\
        --board 9x6 --square 0.10 --origin 1.20,1.50 --board-yaw-deg 0

finds the inner corners (``cv2.findChessboardCornersSB``), solves the camera pose with ``cv2.solvePnP``
using the intrinsics of ``[[robot.sensors.cameras]]`` (its tape-measured ``mount`` resolves the board's
half-turn ambiguity: put in x, y, z to within ~0.5 m) and prints the camera's ``mount = {...}`` line
for ``robot.toml`` and the reprojection error [px]. ``--board 9x6`` counts *inner* corners
(columns along the board's x, rows along its y); corner (i, j) lies at
``origin + R(board_yaw) @ (i * square, j * square)`` on the ground.

The intrinsics (fx, fy, cx, cy, distortion) come from a prior ``cv2.calibrateCamera`` of the same
camera at the same resolution; ``hfov_deg = 2 atan(width / (2 fx))``.
"""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np

from perception.geometry import R_BODY_FROM_OPTICAL, CameraIntrinsics, Mount


def board_points_base(cols: int, rows: int, square: float, origin_xy, yaw: float) -> np.ndarray:
    """(cols*rows, 3) inner-corner positions [m] in ``base_link`` (z = 0), row-major as OpenCV lists them."""
    i, j = np.meshgrid(np.arange(cols), np.arange(rows))
    local = np.column_stack((i.ravel() * square, j.ravel() * square))
    c, s = math.cos(yaw), math.sin(yaw)
    xy = local @ np.array([[c, s], [-s, c]]) + np.asarray(origin_xy, float)
    return np.column_stack((xy, np.zeros(len(xy))))


def mount_from_pnp(rvec, tvec) -> Mount:
    """The camera body :class:`Mount` from ``solvePnP``'s pose (``p_opt = R p_base + t``)."""
    import cv2

    r_opt, _ = cv2.Rodrigues(np.asarray(rvec, float).reshape(3))
    t_opt = np.asarray(tvec, float).reshape(3)
    rot = r_opt.T @ R_BODY_FROM_OPTICAL.T  # body -> base_link
    pos = -r_opt.T @ t_opt
    pitch = math.asin(max(-1.0, min(1.0, -rot[2, 0])))
    roll = math.atan2(rot[2, 1], rot[2, 2])
    yaw = math.atan2(rot[1, 0], rot[0, 0])
    return Mount(float(pos[0]), float(pos[1]), float(pos[2]), roll, pitch, yaw)


def solve_mount(
    image_points: np.ndarray, object_points: np.ndarray, intr: CameraIntrinsics
) -> tuple[Mount, float]:
    """Mount and RMS reprojection error [px] from matched corners (pixels, ``base_link`` points)."""
    import cv2

    img = np.asarray(image_points, np.float64).reshape(-1, 1, 2)
    obj = np.asarray(object_points, np.float64).reshape(-1, 1, 3)
    dist = np.asarray(intr.dist, np.float64)
    ok, rvec, tvec = cv2.solvePnP(obj, img, intr.K, dist, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise RuntimeError("solvePnP found no pose")
    proj, _ = cv2.projectPoints(obj, rvec, tvec, intr.K, dist)
    err = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img.reshape(-1, 2)) ** 2, axis=1))))
    return mount_from_pnp(rvec, tvec), err


def solve_board(
    corners: np.ndarray,
    cols: int,
    rows: int,
    object_points: np.ndarray,
    intr: CameraIntrinsics,
    nominal: Mount | None = None,
) -> tuple[Mount, float]:
    """Mount from detected corners whatever corner OpenCV listed first. The corner grid alone is
    symmetric under a half turn, so of the four orderings those that put the camera above the ground
    are kept and the one nearest the ``nominal`` (tape-measured) camera position wins (the smallest
    reprojection error without one)."""
    grid = np.asarray(corners, float).reshape(rows, cols, 2)
    best = None

    def key(m: Mount, err: float) -> float:
        return math.dist((m.x, m.y, m.z), (nominal.x, nominal.y, nominal.z)) if nominal else err

    for flip_r in (False, True):
        for flip_c in (False, True):
            g = grid[::-1] if flip_r else grid
            g = g[:, ::-1] if flip_c else g
            try:
                m, err = solve_mount(g.reshape(-1, 2), object_points, intr)
            except RuntimeError:
                continue
            if m.z > 0 and err < 2.0 and (best is None or key(m, err) < key(*best)):
                best = (m, err)
    if best is None:
        raise RuntimeError("no camera pose above the ground fits the board")
    return best


def find_corners(gray: np.ndarray, cols: int, rows: int) -> np.ndarray:
    """(cols*rows, 2) sub-pixel inner corners, or raise naming the board size."""
    import cv2

    ok, corners = cv2.findChessboardCornersSB(gray, (cols, rows), flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not ok:
        raise RuntimeError(f"no {cols}x{rows} checkerboard (inner corners) found in the image")
    return corners.reshape(-1, 2)


def mount_toml(m: Mount) -> str:
    return (
        f"mount = {{ x = {m.x:.4f}, y = {m.y:.4f}, z = {m.z:.4f}, roll_deg = {math.degrees(m.roll):.3f}, "
        f"pitch_deg = {math.degrees(m.pitch):.3f}, yaw_deg = {math.degrees(m.yaw):.3f} }}"
    )


def main(argv=None) -> int:
    import cv2

    from robot.runner import load_run_config

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", required=True, help="robot.toml with the camera's intrinsics")
    ap.add_argument("--camera", required=True, help="camera name in [[robot.sensors.cameras]]")
    ap.add_argument("--image", required=True, help="image of the board taken by that camera")
    ap.add_argument("--board", default="9x6", help="inner corners COLSxROWS")
    ap.add_argument("--square", type=float, default=0.1, help="[m] square size")
    ap.add_argument("--origin", default="1.0,0.0", help="[m] x,y of the first inner corner in base_link")
    ap.add_argument("--board-yaw-deg", type=float, default=0.0, help="[deg] board x direction in base_link")
    a = ap.parse_args(argv)
    cfg = load_run_config(a.config)
    cams = {c.name: c for c in cfg.robot.sensors.cameras}
    if a.camera not in cams:
        print(f"calibrate_camera: camera {a.camera!r} not in {a.config} ({sorted(cams)})", file=sys.stderr)
        return 2
    img = cv2.imread(a.image, cv2.IMREAD_GRAYSCALE)
    if img is None:
        print(f"calibrate_camera: cannot read {a.image}", file=sys.stderr)
        return 2
    intr = cams[a.camera].intrinsics()
    if (img.shape[1], img.shape[0]) != (intr.width, intr.height):
        intr = intr.scaled(img.shape[1], img.shape[0])
    cols, rows = (int(v) for v in a.board.lower().split("x"))
    ox, oy = (float(v) for v in a.origin.split(","))
    obj = board_points_base(cols, rows, a.square, (ox, oy), math.radians(a.board_yaw_deg))
    nominal = cams[a.camera].mount.to_mount()  # the tape-measured mount picks the board's orientation
    mount, err = solve_board(find_corners(img, cols, rows), cols, rows, obj, intr, nominal)
    print(f"# camera {a.camera}: reprojection RMS {err:.2f} px")
    print(mount_toml(mount))
    return 0


if __name__ == "__main__":
    sys.exit(main())
