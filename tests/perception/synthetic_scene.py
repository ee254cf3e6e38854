"""Test support: ray-cast a synthetic parking-lot camera image (asphalt, painted lines, a cast shadow, sky)
with its ground-truth marking mask. Independent of the BEV code path (it uses only pixel_to_ground)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from perception.camera import pixel_to_ground
from perception.geometry import CameraIntrinsics, Mount

WHITE = (235, 235, 228)
YELLOW = (225, 190, 40)


@dataclass(frozen=True)
class Paint:
    p0: tuple[float, float]
    p1: tuple[float, float]
    width: float = 0.1
    colour: tuple[int, int, int] = WHITE


def paint_hits(xy: np.ndarray, lines: list[Paint]) -> np.ndarray:
    """Index of the painted line covering each ground point (N,2) [m], -1 where none."""
    hit = np.full(len(xy), -1)
    for i, ln in enumerate(lines):
        a, b = np.asarray(ln.p0, float), np.asarray(ln.p1, float)
        d = b - a
        length = np.hypot(*d)
        t = (xy - a) @ (d / length)
        n = np.abs((xy - a) @ (np.array([-d[1], d[0]]) / length))
        hit[(t >= 0) & (t <= length) & (n <= ln.width / 2)] = i
    return hit


def render(
    intr: CameraIntrinsics,
    mount: Mount,
    lines: list[Paint],
    rng: np.random.Generator,
    shadow: tuple[float, float, float, float] | None = (3.0, 5.5, -4.0, 1.0),
    shadow_gain: float = 0.4,
    noise_std: float = 3.0,
    asphalt: float = 85.0,
    blobs: tuple[tuple[float, float, float], ...] = (),
) -> tuple[np.ndarray, np.ndarray]:
    """(rgb (H,W,3) uint8, paint (H,W) int: index into ``lines`` of the paint at each pixel centre, -1 for
    none). ``shadow`` = (x0, x1, y0, y1) [m] on the ground; ``blobs`` = bright squares (x, y, side) [m]."""
    vs, us = np.mgrid[0 : intr.height, 0 : intr.width]
    uv = np.column_stack((us.ravel(), vs.ravel())).astype(float)
    g = pixel_to_ground(uv, intr, mount)
    ground = np.isfinite(g).all(axis=1) & (np.hypot(g[:, 0], g[:, 1]) < 60.0)
    img = np.empty((len(uv), 3))
    img[:] = (175.0, 195.0, 225.0)  # sky / far background
    gg = g[ground]
    # asphalt: grey with low-frequency patches and a fine texture
    base = asphalt + 10.0 * np.sin(0.9 * gg[:, 0]) * np.cos(0.7 * gg[:, 1]) + rng.normal(0, 6.0, len(gg))
    col = np.repeat(base[:, None], 3, axis=1) * (1.0, 1.0, 1.04)
    hits = paint_hits(gg, lines)
    for i, ln in enumerate(lines):
        col[hits == i] = np.asarray(ln.colour, float) * rng.uniform(0.9, 1.0)
    for bx, by, side in blobs:  # e.g. a light car panel or a puddle of glare, not paint
        inside = (np.abs(gg[:, 0] - bx) <= side / 2) & (np.abs(gg[:, 1] - by) <= side / 2)
        col[inside] = (220.0, 222.0, 225.0)
    if shadow is not None:
        x0, x1, y0, y1 = shadow
        inside = (gg[:, 0] >= x0) & (gg[:, 0] <= x1) & (gg[:, 1] >= y0) & (gg[:, 1] <= y1)
        col[inside] *= shadow_gain
    img[ground] = col
    img += rng.normal(0.0, noise_std, img.shape)
    gt = np.full(len(uv), -1)
    gt[np.flatnonzero(ground)] = hits
    shape = (intr.height, intr.width)
    return np.clip(img, 0, 255).astype(np.uint8).reshape(*shape, 3), gt.reshape(shape)


def default_lot() -> list[Paint]:
    """A few stalls: two long white lines along x, white stall lines across, a yellow line, a double line."""
    return [
        Paint((1.5, 1.2), (8.5, 1.2)),
        Paint((1.5, -1.3), (8.5, -1.3), 0.12),
        Paint((3.0, 1.2), (3.0, 4.0)),
        Paint((5.5, 1.2), (5.5, 4.0)),
        Paint((3.0, -1.3), (3.0, -4.0)),
        Paint((2.0, -0.05), (7.5, -0.05), 0.1, YELLOW),
        Paint((2.0, 0.15), (7.5, 0.15), 0.1, YELLOW),
    ]
