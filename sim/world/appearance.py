"""Appearance randomisation: sun, shadows, asphalt texture and tint, line wear, stains.

:class:`AppearanceConfig` is the user-facing config; every randomisation has its own switch. A preset
(``"hard"``: low sun, long shadows, worn paint, many stains; ``"varied"``: wide ranges of sun and wear,
no shadows) fills in any field the file does not set:
``[appearance] preset = "hard"`` then ``shadows = false`` gives the hard preset without shadows.
:func:`resolve_appearance` draws the concrete :class:`Appearance` of one world from an rng.

Line wear never changes the ground truth: a marking with gaps becomes several geoms
``marking/<id>/<k>`` (k = 0, 1, … from p0 to p1) lying exactly on the GT centre line, the first starting at
p0 and the last ending at p1; gaps are interior only (see ``sim.world.mjcf``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from pydantic import Field, model_validator

from robot.config import Strict
from sim.world.lot import Lot

PRESETS: dict[str, dict[str, Any]] = {
    "default": {},
    "hard": {
        "sun_elevation_deg": (8.0, 20.0),
        "sun_intensity": (0.9, 1.0),
        "ambient": 0.38,
        "shadows": True,
        "shadowsize": 2048,
        "wear_gap_rate": 0.35,
        "wear_fade": (0.15, 0.5),
        "wear_max_gap_share": 0.18,
        "stain_density": 2.5,
        "tint_jitter": 0.06,
    },
    # wide ranges for benchmarks on many lots: any sun from low to high, paint from fresh to worn,
    # stains; no shadows (they triple a CPU frame)
    "varied": {
        "sun_elevation_deg": (10.0, 75.0),
        "sun_intensity": (0.5, 1.0),
        "wear_gap_rate": 0.25,
        "wear_fade": (0.0, 0.45),
        "wear_max_gap_share": 0.15,
        "stain_density": 1.5,
        "tint_jitter": 0.08,
    },
}


class AppearanceConfig(Strict):
    """How the world looks. Ranges (lo, hi) are sampled uniformly when their switch is on."""

    preset: Literal["default", "hard", "varied"] = "default"
    randomize_sun: bool = True
    sun_azimuth_deg: float = Field(135.0, description="[deg] from east, counter-clockwise, when not random")
    sun_elevation_deg: tuple[float, float] = Field(
        (35.0, 70.0), description="[deg] range (lo = value when fixed)"
    )
    sun_intensity: tuple[float, float] = Field((0.6, 0.85), description="directional diffuse, range")
    ambient: float = Field(0.35, ge=0.0, le=1.0)
    shadows: bool = Field(
        False, description="cast shadows (about 3x the render cost on a CPU renderer; on in 'hard')"
    )
    shadowsize: int = Field(2048, ge=256, le=8192)
    sky: bool = Field(True, description="gradient skybox (else a black background; ~10 % faster renders)")
    asphalt_texture: bool = True
    texture_px_per_m: float = Field(10.0, gt=1.0, le=64.0, description="ground texture resolution")
    randomize_tint: bool = True
    asphalt_rgb: tuple[float, float, float] = (0.30, 0.30, 0.31)
    tint_jitter: float = Field(0.04, ge=0.0, le=0.3)
    line_wear: bool = True
    wear_gap_rate: float = Field(0.15, ge=0.0, le=5.0, description="[1/m] gaps/cracks per metre of paint")
    wear_max_gap_share: float = Field(0.12, ge=0.0, le=0.5, description="max share of a line lost to gaps")
    wear_max_gaps: int = Field(3, ge=0, le=20, description="max gaps per line (each gap adds a geom)")
    wear_fade: tuple[float, float] = Field((0.0, 0.25), description="paint blend towards asphalt, range")
    cracks: bool = True
    stains: bool = True
    stain_density: float = Field(0.6, ge=0.0, le=20.0, description="[1/100 m²] oil stains/puddles")

    @model_validator(mode="before")
    @classmethod
    def _preset(cls, data: Any) -> Any:
        if isinstance(data, dict) and data.get("preset") in PRESETS:
            return {**PRESETS[data["preset"]], **data}
        return data


def preset(name: str) -> AppearanceConfig:
    """The named preset with no further changes."""
    return AppearanceConfig(preset=name)


@dataclass(frozen=True, eq=False)
class Appearance:
    """One world's drawn appearance."""

    sun_dir: np.ndarray
    """(3,) unit vector the light travels along (from the sun towards the ground)"""
    sun_diffuse: float
    ambient: float
    shadows: bool
    shadowsize: int
    sky: bool
    asphalt_rgb: tuple[float, float, float]
    texture: np.ndarray | None
    """(H,W,3) uint8 RGB ground texture covering ``texture_bounds``; row 0 = north edge"""
    texture_bounds: tuple[float, float, float, float]
    marking_fade: dict[str, float]
    marking_gaps: dict[str, tuple[tuple[float, float], ...]]
    """per marking id: interior gaps as (s0, s1) [m] along p0 → p1"""


def ground_bounds(lot: Lot, margin: float = 15.0) -> tuple[float, float, float, float]:
    """The ground plane's rectangle [m]: everything plus ``margin``."""
    x0, y0, x1, y1 = lot.extent()
    return (x0 - margin, y0 - margin, x1 + margin, y1 + margin)


def resolve_appearance(params: AppearanceConfig, lot: Lot, rng: np.random.Generator) -> Appearance:
    """Draw the appearance of ``lot`` from ``params`` with ``rng``."""
    lo, hi = params.sun_elevation_deg
    if params.randomize_sun:
        az = math.radians(float(rng.uniform(0.0, 360.0)))
        el = math.radians(float(rng.uniform(lo, hi)))
        inten = float(rng.uniform(*params.sun_intensity))
    else:
        az, el, inten = math.radians(params.sun_azimuth_deg), math.radians(lo), params.sun_intensity[0]
    to_sun = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    rgb = np.array(params.asphalt_rgb)
    if params.randomize_tint:
        rgb = np.clip(
            rgb
            + rng.uniform(-1, 1) * params.tint_jitter
            + rng.uniform(-0.5, 0.5, 3) * params.tint_jitter * 0.5,
            0,
            1,
        )
    fade: dict[str, float] = {}
    gaps: dict[str, tuple[tuple[float, float], ...]] = {}
    for m in lot.markings:
        if params.line_wear:
            fade[m.id] = float(rng.uniform(*params.wear_fade))
            gaps[m.id] = _gaps(m.length, params, rng)
        else:
            fade[m.id] = 0.0
            gaps[m.id] = ()
    gb = ground_bounds(lot)
    tex = _texture(lot, params, rgb, gb, rng) if params.asphalt_texture else None
    return Appearance(
        -to_sun,
        inten,
        params.ambient,
        params.shadows,
        params.shadowsize,
        params.sky,
        tuple(float(c) for c in rgb),
        tex,
        gb,
        fade,
        gaps,
    )


def _gaps(length: float, p: AppearanceConfig, rng: np.random.Generator) -> tuple[tuple[float, float], ...]:
    """Interior gaps of a line of ``length`` [m]: short cracks (2–6 cm) and worn gaps (10–40 cm)."""
    margin = 0.25
    if length < 2 * margin + 0.5:
        return ()
    n = min(int(rng.poisson(p.wear_gap_rate * length)), p.wear_max_gaps)
    budget = p.wear_max_gap_share * length
    out: list[tuple[float, float]] = []
    for _ in range(n):
        crack = p.cracks and rng.random() < 0.5
        g = float(rng.uniform(0.02, 0.06) if crack else rng.uniform(0.10, 0.40))
        s0 = float(rng.uniform(margin, length - margin - g))
        if g > budget or any(s0 < b + 0.05 and s0 + g > a - 0.05 for a, b in out):
            continue
        out.append((s0, s0 + g))
        budget -= g
    return tuple(sorted(out))


def _noise(shape: tuple[int, int], cells: int, rng: np.random.Generator) -> np.ndarray:
    """Smooth value noise in [-1, 1] with ~``cells`` features along the longer side."""
    import cv2

    h, w = shape
    gh, gw = max(2, int(cells * h / max(h, w)) + 1), max(2, int(cells * w / max(h, w)) + 1)
    grid = rng.uniform(-1.0, 1.0, (gh, gw)).astype(np.float32)
    return cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)


def _texture(lot: Lot, p: AppearanceConfig, rgb: np.ndarray, gb, rng: np.random.Generator) -> np.ndarray:
    """Ground texture: grass/concrete outside, asphalt grain inside the paved area, stains, cracks."""
    import cv2

    gx0, gy0, gx1, gy1 = gb
    ppm = p.texture_px_per_m
    w = min(4096, int(round((gx1 - gx0) * ppm)))
    h = min(4096, int(round((gy1 - gy0) * ppm)))
    sx, sy = w / (gx1 - gx0), h / (gy1 - gy0)

    def px(x, y):  # map metres -> pixel (col, row), row 0 at the north edge
        return (x - gx0) * sx, (gy1 - y) * sy

    grain = (
        0.5 * _noise((h, w), max(w, h) // 3, rng)
        + 0.3 * _noise((h, w), max(w, h) // 12, rng)
        + 0.2 * _noise((h, w), 12, rng)
    )
    outside = np.array([0.42, 0.47, 0.36])
    img = outside[None, None, :] * (1.0 + 0.08 * grain[..., None])
    bx0, by0, bx1, by1 = lot.bounds
    c0, r0 = px(bx0, by1)
    c1, r1 = px(bx1, by0)
    c0, r0, c1, r1 = int(round(c0)), int(round(r0)), int(round(c1)), int(round(r1))
    img[r0:r1, c0:c1] = rgb[None, None, :] * (1.0 + 0.10 * grain[r0:r1, c0:c1, None])
    img = np.clip(img, 0.0, 1.0)
    if p.stains:
        area = (bx1 - bx0) * (by1 - by0)
        layer = np.zeros((h, w), np.float32)
        for _ in range(int(rng.poisson(p.stain_density * area / 100.0))):
            x, y = rng.uniform(bx0 + 0.5, bx1 - 0.5), rng.uniform(by0 + 0.5, by1 - 0.5)
            ax, ay = rng.uniform(0.2, 1.2, 2)
            c, r = px(x, y)
            cv2.ellipse(
                layer,
                (int(c), int(r)),
                (max(1, int(ax * sx)), max(1, int(ay * sy))),
                float(rng.uniform(0, 180)),
                0,
                360,
                float(rng.uniform(0.25, 0.6)),
                -1,
            )
        layer = cv2.GaussianBlur(layer, (0, 0), 1.5)
        img *= (1.0 - layer)[..., None]
    if p.cracks:
        layer = np.zeros((h, w), np.float32)
        n = int(rng.poisson(0.01 * (bx1 - bx0) * (by1 - by0) / 10.0))
        for _ in range(n):
            x, y = rng.uniform(bx0, bx1), rng.uniform(by0, by1)
            pts = [(x, y)]
            ang = rng.uniform(0, 2 * math.pi)
            for _ in range(int(rng.integers(3, 9))):
                ang += rng.normal(0, 0.5)
                step = rng.uniform(0.3, 1.0)
                x, y = x + step * math.cos(ang), y + step * math.sin(ang)
                pts.append((x, y))
            poly = np.array([px(a, b) for a, b in pts], np.int32)
            cv2.polylines(layer, [poly], False, 0.25, 1)
        img *= (1.0 - layer)[..., None]
    return (np.clip(img, 0, 1) * 255).round().astype(np.uint8)
