"""Pinhole camera model and inverse perspective mapping (IPM) onto the ground plane z = 0 of ``base_link``.

Frames: a camera ``Mount`` is the pose of the camera *body* frame (x forward, y left, z up) in ``base_link``;
the *optical* frame (z forward, x right, y down, as OpenCV) is the body frame rotated by
``R_BODY_FROM_OPTICAL``. So a point ``p`` [m] in ``base_link`` has optical coordinates
``p_opt = R_opt @ p + t_opt`` with ``R_opt = R_BODY_FROM_OPTICAL.T @ mount.rotation.T`` and
``t_opt = -R_opt @ mount.translation``. Pixels are (u, v) = (column, row) [px] with (0, 0) the centre of the
top-left pixel (OpenCV). Distortion is OpenCV's (k1, k2, p1, p2, k3).

Pairs of inverse functions (tested by round trip):
``project_points`` / ``pixel_to_ground`` (image <-> ground) and ``BevWarper.bev_to_base`` / ``base_to_bev``
(BEV image <-> ground).

BEV image layout (``BevSpec``): forward is up, left is left. Pixel (row r, col c) has its centre at
``x = x_max - (r + 0.5) * m_per_px``, ``y = y_max - (c + 0.5) * m_per_px``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from perception.geometry import R_BODY_FROM_OPTICAL, CameraIntrinsics, Mount


def camera_extrinsics(mount: Mount) -> tuple[np.ndarray, np.ndarray]:
    """(R_opt (3,3), t_opt (3,)) such that ``p_opt = R_opt @ p_base + t_opt`` [m]."""
    r_base_from_opt = mount.rotation @ R_BODY_FROM_OPTICAL
    r_opt = r_base_from_opt.T
    return r_opt, -r_opt @ mount.translation


def _has_distortion(intr: CameraIntrinsics) -> bool:
    return any(abs(d) > 0.0 for d in intr.dist)


def _dist(intr: CameraIntrinsics) -> np.ndarray:
    return np.asarray(intr.dist, dtype=np.float64)


def project_points(pts_base: np.ndarray, intr: CameraIntrinsics, mount: Mount) -> np.ndarray:
    """Project (N,3) points [m] in ``base_link`` to (N,2) pixels (u, v) [px], applying the lens distortion.

    Points at or behind the camera's image plane (optical z <= 1e-9 m) give NaN.
    """
    pts = np.asarray(pts_base, dtype=np.float64).reshape(-1, 3)
    r_opt, t_opt = camera_extrinsics(mount)
    p = pts @ r_opt.T + t_opt
    out = np.full((len(pts), 2), np.nan)
    ok = p[:, 2] > 1e-9
    if not ok.any():
        return out
    if _has_distortion(intr):
        uv, _ = cv2.projectPoints(p[ok].reshape(-1, 1, 3), np.zeros(3), np.zeros(3), intr.K, _dist(intr))
        out[ok] = uv.reshape(-1, 2)
    else:
        q = p[ok]
        out[ok, 0] = intr.fx * q[:, 0] / q[:, 2] + intr.cx
        out[ok, 1] = intr.fy * q[:, 1] / q[:, 2] + intr.cy
    return out


def pixel_rays(uv: np.ndarray, intr: CameraIntrinsics) -> np.ndarray:
    """(N,2) pixels [px] -> (N,3) optical-frame ray directions (x_n, y_n, 1) with the distortion removed."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    if _has_distortion(intr) and len(uv):
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
        n = cv2.undistortPoints(uv.reshape(-1, 1, 2), intr.K, _dist(intr), None, None, criteria=crit)
        n = n.reshape(-1, 2)
    else:
        n = np.column_stack(((uv[:, 0] - intr.cx) / intr.fx, (uv[:, 1] - intr.cy) / intr.fy))
    return np.column_stack((n, np.ones(len(n))))


def distortion_problem(intr: CameraIntrinsics, step: int = 8, tol_px: float | None = None) -> str:
    """What makes ``intr``'s lens distortion no lens over its image ("" when it is one): a pixel whose
    ray cannot be found (the iterative undistortion gives NaN or a ray that does not project back to the
    pixel within ``tol_px``), or rays that fold (not increasing along a row or a column). Checked on a
    grid every ``step`` px and the image's border. ``tol_px`` None: 1 % of the image diagonal; the
    iteration's own error at strong but real distortion stays within a few pixels (2.2 px at k1 = -0.2,
    k2 = 0.05 and 110° across 640 px), a pixel with no ray misses by hundreds."""
    if not _has_distortion(intr):
        return ""
    if tol_px is None:
        tol_px = 0.01 * math.hypot(intr.width, intr.height)
    us = np.unique(np.r_[np.arange(0, intr.width, step), intr.width - 1]).astype(np.float64)
    vs = np.unique(np.r_[np.arange(0, intr.height, step), intr.height - 1]).astype(np.float64)
    u, v = np.meshgrid(us, vs)
    uv = np.column_stack((u.ravel(), v.ravel()))
    with np.errstate(all="ignore"):
        n = pixel_rays(uv, intr)
        if not np.isfinite(n).all():
            return "some pixels have no ray"
        back, _ = cv2.projectPoints(n.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), intr.K, _dist(intr))
    err = np.linalg.norm(back.reshape(-1, 2) - uv, axis=1)
    if not np.all(err <= tol_px):
        k = int(np.nanargmax(np.where(np.isfinite(err), err, np.inf)))
        px = f"({uv[k, 0]:.0f}, {uv[k, 1]:.0f})"
        return f"pixel {px} does not project back from its ray ({err[k]:.3g} px off)"
    xn, yn = n[:, 0].reshape(u.shape), n[:, 1].reshape(u.shape)
    if not (np.all(np.diff(xn, axis=1) > 0) and np.all(np.diff(yn, axis=0) > 0)):
        return "the rays fold (two pixels look the same way)"
    return ""


def pixel_to_ground(uv: np.ndarray, intr: CameraIntrinsics, mount: Mount) -> np.ndarray:
    """(N,2) pixels (u, v) [px] -> (N,2) ``base_link`` (x, y) [m] where the pixel's ray meets z = 0.

    Rays that do not hit the ground in front of the camera (at or above the horizon) give NaN.
    """
    rays = pixel_rays(uv, intr)
    r_opt, _ = camera_extrinsics(mount)
    d = rays @ r_opt  # base-frame directions: R_opt.T @ ray, row-wise
    c = mount.translation
    out = np.full((len(d), 2), np.nan)
    ok = d[:, 2] < -1e-12
    s = -c[2] / d[ok, 2]
    ok_idx = np.flatnonzero(ok)
    good = s > 0.0
    out[ok_idx[good]] = c[:2] + s[good, None] * d[ok_idx[good], :2]
    return out


def ground_depth_map(intr: CameraIntrinsics, mount: Mount) -> np.ndarray:
    """(H,W) float32 optical-axis depth [m] at which each pixel's ray meets the ground z = 0 of
    ``base_link`` (what a depth camera sees of a flat, empty lot); inf at and above the horizon."""
    vs, us = np.mgrid[0 : intr.height, 0 : intr.width]
    rays = pixel_rays(np.column_stack((us.ravel(), vs.ravel())), intr)  # (x_n, y_n, 1): depth = ray scale
    r_opt, _ = camera_extrinsics(mount)
    dz = rays @ r_opt[:, 2]  # base-frame z of each ray
    out = np.full(len(dz), np.inf)
    down = dz < -1e-12
    out[down] = -mount.translation[2] / dz[down]
    out[out <= 0.0] = np.inf
    return out.reshape(intr.height, intr.width).astype(np.float32)


def ground_homography(intr: CameraIntrinsics, mount: Mount) -> np.ndarray:
    """3x3 H with ``[u, v, 1] ~ H @ [x, y, 1]``: ground (x, y) [m] on z = 0 to *undistorted* pixels [px].

    Its inverse maps pixels back to the ground. Lens distortion is not representable by a homography;
    ``pixel_to_ground`` / ``BevWarper`` handle it exactly.
    """
    r_opt, t_opt = camera_extrinsics(mount)
    h = intr.K @ np.column_stack((r_opt[:, 0], r_opt[:, 1], t_opt))
    return h / h[2, 2] if abs(h[2, 2]) > 1e-12 else h


def depth_to_points(
    depth: np.ndarray, intr: CameraIntrinsics, mount: Mount, stride: int = 1, return_pixels: bool = False
):
    """Depth image (H,W) [m] -> (N,3) points [m] in ``base_link`` (and, with ``return_pixels``, the (N,2)
    pixels (u, v) they came from).

    ``depth`` is the optical-axis depth (z in the optical frame, what MuJoCo's depth renderer and most RGB-D
    cameras give), not the ray length. Pixels with depth <= 0, NaN or inf are skipped; every ``stride``-th
    row and column is used. An empty or all-invalid image gives a (0,3) array. The pixel grid and its rays
    are computed once per (image size, stride, intrinsics).
    """
    depth = np.asarray(depth)
    stride = max(1, int(stride))
    z = np.asarray(depth[::stride, ::stride], dtype=np.float64).ravel()
    uv_all, rays = _pixel_grid_rays(depth.shape[:2], stride, intr)
    ok = np.isfinite(z) & (z > 0.0)
    uv = uv_all[ok]
    if not ok.any():
        return (np.zeros((0, 3)), uv) if return_pixels else np.zeros((0, 3))
    p_opt = rays[ok] * z[ok, None]
    r_opt, t_opt = camera_extrinsics(mount)
    pts = (p_opt - t_opt) @ r_opt  # R_opt.T @ (p - t)
    return (pts, uv) if return_pixels else pts


@lru_cache(maxsize=8)
def _pixel_grid_rays(
    shape: tuple[int, int], stride: int, intr: CameraIntrinsics
) -> tuple[np.ndarray, np.ndarray]:
    """(M,2) pixels (u, v) [px] of every ``stride``-th row and column of an image of ``shape`` (row-major)
    and their (M,3) optical-frame rays (:func:`pixel_rays`); read-only (shared between calls)."""
    vs, us = np.mgrid[0 : shape[0] : stride, 0 : shape[1] : stride]
    uv = np.column_stack((us.ravel(), vs.ravel())).astype(np.float64)
    rays = pixel_rays(uv, intr)
    uv.flags.writeable = False
    rays.flags.writeable = False
    return uv, rays


@dataclass(frozen=True)
class BevSpec:
    """Bird's-eye-view region in ``base_link``: x_min..x_max forward, y_min..y_max left [m];
    m_per_px [m/px]."""

    x_min: float = 1.0
    x_max: float = 9.0
    y_min: float = -5.0
    y_max: float = 5.0
    m_per_px: float = 0.02

    def __post_init__(self):
        if not (self.x_max > self.x_min and self.y_max > self.y_min and self.m_per_px > 0.0):
            raise ValueError(f"BevSpec needs x_max > x_min, y_max > y_min, m_per_px > 0; got {self}")

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols) [px] of the BEV image."""
        return (
            int(round((self.x_max - self.x_min) / self.m_per_px)),
            int(round((self.y_max - self.y_min) / self.m_per_px)),
        )

    def bev_to_base(self, rc: np.ndarray) -> np.ndarray:
        """(N,2) BEV (row, col) [px] -> (N,2) ``base_link`` (x, y) [m] (pixel centres at integer rc)."""
        rc = np.asarray(rc, dtype=np.float64).reshape(-1, 2)
        return np.column_stack(
            (self.x_max - (rc[:, 0] + 0.5) * self.m_per_px, self.y_max - (rc[:, 1] + 0.5) * self.m_per_px)
        )

    def base_to_bev(self, xy: np.ndarray) -> np.ndarray:
        """(N,2) ``base_link`` (x, y) [m] -> (N,2) BEV (row, col) [px]; inverse of ``bev_to_base``."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        return np.column_stack(
            ((self.x_max - xy[:, 0]) / self.m_per_px - 0.5, (self.y_max - xy[:, 1]) / self.m_per_px - 0.5)
        )

    def bev_from_ground(self) -> np.ndarray:
        """3x3 affine homography ``[c, r, 1] ~ A @ [x, y, 1]`` (OpenCV (col, row) order)."""
        m = self.m_per_px
        return np.array(
            [[0.0, -1.0 / m, self.y_max / m - 0.5], [-1.0 / m, 0.0, self.x_max / m - 0.5], [0.0, 0.0, 1.0]]
        )


class BevWarper:
    """Precomputed IPM warp of image-space masks into the metric BEV of ``spec``.

    Built once per (intrinsics, mount, spec). Without distortion it uses ``cv2.warpPerspective`` with the
    ground homography composed with the BEV affine map; with distortion (or ``method="remap"``) a fixed-point
    ``cv2.remap`` table that applies the exact distorted projection. ``valid`` marks BEV pixels that see the
    image (inside the frame, below the horizon).
    """

    def __init__(self, intr: CameraIntrinsics, mount: Mount, spec: BevSpec = BevSpec(), method: str = "auto"):
        if method not in ("auto", "remap", "perspective"):
            raise ValueError(f"BevWarper method must be auto|remap|perspective, got {method!r}")
        self.intr, self.mount, self.spec = intr, mount, spec
        if method == "auto":
            method = "remap" if _has_distortion(intr) else "perspective"
        if method == "perspective" and _has_distortion(intr):
            raise ValueError("BevWarper: method='perspective' cannot model lens distortion; use 'remap'")
        self.method = method
        rows, cols = spec.shape
        rr, cc = np.mgrid[0:rows, 0:cols]
        ground = spec.bev_to_base(np.column_stack((rr.ravel(), cc.ravel())))
        pts = np.column_stack((ground, np.zeros(len(ground))))
        uv = project_points(pts, intr, mount).reshape(rows, cols, 2)
        # A ground point behind the camera projects to NaN; beyond the horizon the image is of the sky.
        inside = np.isfinite(uv).all(axis=2)
        self._behind = ~inside if not inside.all() else None
        inside &= (uv[..., 0] >= -0.5) & (uv[..., 0] <= intr.width - 0.5)
        inside &= (uv[..., 1] >= -0.5) & (uv[..., 1] <= intr.height - 0.5)
        self.valid = inside
        # image pixel -> BEV pixel (col, row) homography for warpPerspective (WARP_INVERSE_MAP not used)
        self.H_bev_from_img = spec.bev_from_ground() @ np.linalg.inv(ground_homography(intr, mount))
        uvf = np.where(inside[..., None], uv, -10.0).astype(np.float32)
        self._map1, self._map2 = cv2.convertMaps(uvf[..., 0], uvf[..., 1], cv2.CV_16SC2)
        self._map_f = uvf

    def warp(self, img: np.ndarray, interpolation: int = cv2.INTER_NEAREST, border: int = 0) -> np.ndarray:
        """Warp an (H,W) or (H,W,C) image/mask of the camera into the (rows, cols) BEV.

        Default nearest-neighbour keeps class labels intact. BEV pixels outside the view get ``border``.
        """
        rows, cols = self.spec.shape
        if self.method == "perspective":
            out = cv2.warpPerspective(
                img,
                self.H_bev_from_img,
                (cols, rows),
                flags=interpolation,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=border,
            )
            # a homography also "sees" ground behind the camera (mirrored through the horizon): blank it.
            if self._behind is not None:
                out[self._behind] = border
            return out
        if interpolation == cv2.INTER_NEAREST:
            return cv2.remap(
                img, self._map1, self._map2, interpolation, borderMode=cv2.BORDER_CONSTANT, borderValue=border
            )
        return cv2.remap(
            img,
            self._map_f[..., 0],
            self._map_f[..., 1],
            interpolation,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=border,
        )

    def bev_to_base(self, rc: np.ndarray) -> np.ndarray:
        """(N,2) BEV (row, col) [px] -> (N,2) ``base_link`` (x, y) [m]."""
        return self.spec.bev_to_base(rc)

    def base_to_bev(self, xy: np.ndarray) -> np.ndarray:
        """(N,2) ``base_link`` (x, y) [m] -> (N,2) BEV (row, col) [px]."""
        return self.spec.base_to_bev(xy)
