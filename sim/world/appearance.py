"""Appearance randomisation: how the world looks, and how a camera images it.

:class:`AppearanceConfig` is the user-facing config; every randomisation has its own field, so a sweep can
vary any of them. The presets fill in any field the file does not set: ``"hard"`` (low sun, long
shadows, worn paint, many stains), ``"varied"`` (wide ranges of sun and wear, no shadows: for
benchmarks on many lots) and ``"random"`` (domain randomisation for training data: every
ground material, lighting, decoration and imaging effect below drawn per world or per frame);
``[appearance] preset = "hard"`` then ``shadows = false`` gives the hard preset without shadows.
:func:`resolve_appearance` draws the concrete :class:`Appearance` of one world from an rng; the default
preset draws exactly what it always drew, so default worlds are unchanged by the fields added since.

What can be drawn, per world:

* **ground material** (``ground``): ``asphalt`` (tone from fresh black to worn grey, ``ground_tone``;
  grain and aggregate), ``concrete`` (slabs ``slab_size`` apart with dark joints), ``pavers`` (running-bond
  bricks ``paver_size`` long with sand joints, per-brick tone), ``garage`` (smooth painted floor with a
  glossy reflection, ``gloss``); over it stains, ``patch_density`` repair patches, ``tyre_mark_density``
  tyre marks, ``leaf_density`` leaves, cracks; ``wet_prob``: a wet ground (darker, reflective, puddles);
* **lighting** (``lighting``): ``sun``, ``overcast`` (dim diffuse, bright ambient, no shadows), ``dusk``
  (a low orange sun, a dark blue sky, lamps on), ``night`` (no sun, lamp posts as spot lights),
  ``indoor`` (a ceiling and rows of ceiling lights);
* **paint** beyond the lot's own lines (``decorations``): T/L corner bars at the separators' entrance
  ends and U bars closing double pairs (``corner_marks``), separators painted as short stubs at both
  ends (``stub_prob``), stall numbers (``stall_numbers``), aisle arrows (``arrows``), hatched stalls
  (``hatching``) and crosswalks (``crosswalks``); ``paint_jitter`` varies the paint's colour.

Per frame (``imaging``, :class:`ImagingConfig`, applied by :func:`apply_imaging` to a rendered image):
exposure, white balance, sensor noise, motion blur, vignetting, JPEG compression; lens distortion is
drawn for the camera model (``ImagingConfig.distortion_k1``) and rendered by the camera itself.

Line wear never changes the ground truth: a marking with gaps becomes several geoms
``marking/<id>/<k>`` (k = 0, 1, … from p0 to p1) lying exactly on the GT centre line, the first starting at
p0 and the last ending at p1; gaps are interior only (see ``sim.world.mjcf``). Decorations are paint but
not lot markings: geoms ``marking/deco/<k>`` (labelled MARKING in the label images, absent from the
ground-truth line list).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any, Literal

import numpy as np
from pydantic import Field, model_validator

from robot.config import Strict
from sim.world.lot import Lot

Ground = Literal["asphalt", "concrete", "pavers", "garage"]
Lighting = Literal["sun", "overcast", "dusk", "night", "indoor"]

GROUNDS: tuple[str, ...] = ("asphalt", "concrete", "pavers", "garage")
LIGHTINGS: tuple[str, ...] = ("sun", "overcast", "dusk", "night", "indoor")
MAX_LAMPS = 6
"""lamps of a world besides the sun (the renderer lights at most 8 sources, its head light included)"""


class ImagingConfig(Strict):
    """How a camera images the world, drawn per frame by :func:`draw_imaging` (ranges lo, hi; (0, 0) or
    (1, 1) = off). Applied to rendered images by :func:`apply_imaging`."""

    auto_exposure: tuple[float, float] = Field(
        (0.0, 0.0), description="[8-bit levels] range of the mean level an auto-exposure aims at (0: off)"
    )
    exposure: tuple[float, float] = Field((1.0, 1.0), description="gain range, drawn log-uniformly")
    gamma: tuple[float, float] = Field((1.0, 1.0), description="tone curve exponent range")
    white_balance: float = Field(0.0, ge=0.0, le=0.5, description="max relative gain error per channel")
    noise_std: tuple[float, float] = Field((0.0, 0.0), description="[8-bit levels] extra sensor noise 1σ")
    motion_blur_px: tuple[float, float] = Field((0.0, 0.0), description="[px] blur streak length range")
    vignetting: tuple[float, float] = Field((0.0, 0.0), description="corner darkening share range")
    jpeg_quality: tuple[int, int] = Field((100, 100), description="JPEG quality range (100: no JPEG)")
    distortion_k1: tuple[float, float] = Field(
        (0.0, 0.0), description="radial distortion k1 range of the camera model (k2 = -k1 / 4)"
    )

    @model_validator(mode="after")
    def _ranges(self) -> ImagingConfig:
        for name in (
            "auto_exposure",
            "exposure",
            "gamma",
            "noise_std",
            "motion_blur_px",
            "vignetting",
            "jpeg_quality",
        ):
            lo, hi = getattr(self, name)
            if lo > hi or lo < 0:
                raise ValueError(f"{name}: expected 0 <= lo <= hi, got ({lo}, {hi})")
        if self.exposure[0] <= 0 or self.gamma[0] <= 0:
            raise ValueError("exposure and gamma must be > 0")
        if not (self.jpeg_quality[0] >= 1 and self.jpeg_quality[1] <= 100):
            raise ValueError(f"jpeg_quality: expected 1..100, got {self.jpeg_quality}")
        lo, hi = self.distortion_k1
        if lo > hi:
            raise ValueError(f"distortion_k1: expected lo <= hi, got ({lo}, {hi})")
        for k1 in (lo, hi):  # the lens's slope is linear in k1: both ends good, every k1 between too
            problem = _training_lens_problem(k1)
            if problem:
                raise ValueError(f"distortion_k1: {k1} is no lens at {WIDEST_VIEW_DEG}° across: {problem}")
        return self


WIDEST_VIEW_DEG = 110.0
"""[deg] the widest horizontal field of view a distorted training view is drawn with (sim.learn.dataset)"""


@lru_cache(maxsize=64)
def _training_lens_problem(k1: float) -> str:
    """``perception.camera.distortion_problem`` of the widest training view with radial ``k1``
    (k2 = -k1 / 4); cached: every scenario with a randomised appearance checks the same range."""
    from perception.camera import distortion_problem
    from perception.geometry import CameraIntrinsics

    return distortion_problem(
        CameraIntrinsics.from_fov(640, 480, WIDEST_VIEW_DEG, dist=(k1, -k1 / 4, 0.0, 0.0, 0.0))
    )


RANDOM_IMAGING = {
    "auto_exposure": (70.0, 150.0),
    "exposure": (0.7, 1.4),
    "gamma": (0.8, 1.25),
    "white_balance": 0.12,
    "noise_std": (0.0, 6.0),
    "motion_blur_px": (0.0, 5.0),
    "vignetting": (0.0, 0.45),
    "jpeg_quality": (35, 100),
    "distortion_k1": (-0.25, 0.05),
}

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
    "random": {
        "sun_elevation_deg": (6.0, 75.0),
        "sun_intensity": (0.45, 1.0),
        "ambient": 0.35,
        "ambient_jitter": 0.15,
        "shadows": True,
        "shadow_prob": 0.5,
        "shadowsize": 2048,
        "texture_px_per_m": 40.0,
        "ground": GROUNDS,
        "ground_weights": (0.45, 0.2, 0.2, 0.15),
        "ground_tone": (0.4, 1.9),
        "tint_jitter": 0.06,
        "aggregate": 0.6,
        "wear_gap_rate": 0.3,
        "wear_fade": (0.0, 0.55),
        "wear_max_gap_share": 0.2,
        "stain_density": 2.0,
        "crack_density": 1.5,
        "patch_density": 0.8,
        "tyre_mark_density": 1.0,
        "leaf_density": 1.5,
        "wet_prob": 0.15,
        "gloss": (0.05, 0.3),
        "lighting": LIGHTINGS,
        "lighting_weights": (0.45, 0.2, 0.12, 0.1, 0.13),
        "paint_jitter": 0.08,
        "corner_marks": 0.35,
        "stub_prob": 0.2,
        "stall_numbers": 0.3,
        "arrows": 0.3,
        "hatching": 0.15,
        "crosswalks": 0.3,
        "imaging": RANDOM_IMAGING,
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


def _weights(name: str, options: tuple, weights: tuple | None) -> None:
    if weights is not None and (len(weights) != len(options) or min(weights) < 0 or sum(weights) <= 0):
        raise ValueError(f"{name}_weights: one weight >= 0 per {name} option ({len(options)}), got {weights}")


class AppearanceConfig(Strict):
    """How the world looks. Ranges (lo, hi) are sampled uniformly when their switch is on; a tuple of
    options (``ground``, ``lighting``) is drawn from once per world (with ``*_weights``, else uniformly)."""

    preset: Literal["default", "hard", "varied", "random"] = "default"
    randomize_sun: bool = True
    sun_azimuth_deg: float = Field(135.0, description="[deg] from east, counter-clockwise, when not random")
    sun_elevation_deg: tuple[float, float] = Field(
        (35.0, 70.0), description="[deg] range (lo = value when fixed)"
    )
    sun_intensity: tuple[float, float] = Field((0.6, 0.85), description="directional diffuse, range")
    ambient: float = Field(0.35, ge=0.0, le=1.0)
    ambient_jitter: float = Field(0.0, ge=0.0, le=0.5, description="ambient drawn in ambient ± this")
    shadows: bool = Field(
        False, description="cast shadows (about 3x the render cost on a CPU renderer; on in 'hard')"
    )
    shadow_prob: float = Field(
        1.0, ge=0.0, le=1.0, description="with shadows on: share of worlds that cast them"
    )
    shadowsize: int = Field(2048, ge=256, le=8192)
    sky: bool = Field(True, description="gradient skybox (else a black background; ~10 % faster renders)")
    lighting: tuple[Lighting, ...] = Field(
        ("sun",), min_length=1, description="sun|overcast|dusk|night|indoor"
    )
    lighting_weights: tuple[float, ...] | None = None
    lamp_intensity: tuple[float, float] = Field((0.5, 1.0), description="night/dusk/indoor lamps, range")
    # ground
    ground: tuple[Ground, ...] = Field(
        ("asphalt",), min_length=1, description="asphalt|concrete|pavers|garage"
    )
    ground_weights: tuple[float, ...] | None = None
    asphalt_texture: bool = True
    texture_px_per_m: float = Field(10.0, gt=1.0, le=64.0, description="ground texture resolution")
    randomize_tint: bool = True
    asphalt_rgb: tuple[float, float, float] = (0.30, 0.30, 0.31)
    tint_jitter: float = Field(0.04, ge=0.0, le=0.3)
    ground_tone: tuple[float, float] = Field(
        (1.0, 1.0), description="brightness factor range of the paved ground (age: fresh dark .. worn grey)"
    )
    aggregate: float = Field(0.0, ge=0.0, le=1.0, description="asphalt aggregate speckle strength")
    slab_size: tuple[float, float] = Field((3.0, 6.0), description="[m] concrete joint spacing range")
    paver_size: tuple[float, float] = Field((0.12, 0.3), description="[m] paver length range")
    gloss: tuple[float, float] = Field((0.1, 0.3), description="garage/wet floor reflectance range")
    wet_prob: float = Field(0.0, ge=0.0, le=1.0, description="share of worlds with a wet ground")
    # paint
    line_wear: bool = True
    wear_gap_rate: float = Field(0.15, ge=0.0, le=5.0, description="[1/m] gaps/cracks per metre of paint")
    wear_max_gap_share: float = Field(0.12, ge=0.0, le=0.5, description="max share of a line lost to gaps")
    wear_max_gaps: int = Field(3, ge=0, le=20, description="max gaps per line (each gap adds a geom)")
    wear_fade: tuple[float, float] = Field((0.0, 0.25), description="paint blend towards asphalt, range")
    paint_jitter: float = Field(0.0, ge=0.0, le=0.3, description="paint colour variation per world")
    corner_marks: float = Field(0.0, ge=0.0, le=1.0, description="share of separators with a T/L/U bar")
    stub_prob: float = Field(0.0, ge=0.0, le=1.0, description="share of worlds whose separators are stubs")
    stall_numbers: float = Field(0.0, ge=0.0, le=1.0, description="share of stalls with a painted number")
    arrows: float = Field(0.0, ge=0.0, le=1.0, description="share of route legs with an arrow")
    hatching: float = Field(0.0, ge=0.0, le=1.0, description="share of empty stalls hatched")
    crosswalks: float = Field(0.0, ge=0.0, le=1.0, description="share of route legs with a crosswalk")
    # dirt
    cracks: bool = True
    crack_density: float = Field(0.1, ge=0.0, le=20.0, description="[1/100 m²] crack lines")
    stains: bool = True
    stain_density: float = Field(0.6, ge=0.0, le=20.0, description="[1/100 m²] oil stains/puddles")
    patch_density: float = Field(0.0, ge=0.0, le=10.0, description="[1/100 m²] repair patches")
    tyre_mark_density: float = Field(0.0, ge=0.0, le=10.0, description="[1/100 m²] tyre marks")
    leaf_density: float = Field(0.0, ge=0.0, le=20.0, description="[1/100 m²] clusters of leaves")
    imaging: ImagingConfig = ImagingConfig()

    @model_validator(mode="before")
    @classmethod
    def _preset(cls, data: Any) -> Any:
        if isinstance(data, dict) and data.get("preset") in PRESETS:
            return {**PRESETS[data["preset"]], **data}
        return data

    @model_validator(mode="after")
    def _check(self) -> AppearanceConfig:
        _weights("ground", self.ground, self.ground_weights)
        _weights("lighting", self.lighting, self.lighting_weights)
        for name in (
            "sun_elevation_deg",
            "sun_intensity",
            "ground_tone",
            "slab_size",
            "paver_size",
            "gloss",
            "wear_fade",
            "lamp_intensity",
        ):
            lo, hi = getattr(self, name)
            if lo > hi or lo < 0:
                raise ValueError(f"{name}: expected 0 <= lo <= hi, got ({lo}, {hi})")
        if self.slab_size[0] <= 0.5 or self.paver_size[0] <= 0.04:
            raise ValueError("slab_size must exceed 0.5 m and paver_size 0.04 m")
        return self


def preset(name: str) -> AppearanceConfig:
    """The named preset with no further changes."""
    return AppearanceConfig(preset=name)


@dataclass(frozen=True)
class Lamp:
    """A spot light: position [m, map], direction (unit, downwards), RGB diffuse, cone half-angle [deg]."""

    pos: tuple[float, float, float]
    dir: tuple[float, float, float]
    rgb: tuple[float, float, float]
    cutoff_deg: float


@dataclass(frozen=True)
class Paint:
    """A painted stripe that is not a lot marking (a decoration): centre line p0 → p1 [m, map], width [m],
    RGB in 0..1."""

    p0: tuple[float, float]
    p1: tuple[float, float]
    width: float
    rgb: tuple[float, float, float]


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
    ground: str = "asphalt"
    lighting: str = "sun"
    sun_rgb: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """colour of the sun (its diffuse is ``sun_diffuse`` times this)"""
    ambient_rgb: tuple[float, float, float] = (1.0, 1.0, 1.0)
    sky_rgb: tuple[tuple[float, float, float], tuple[float, float, float]] = (
        (0.62, 0.74, 0.88),
        (0.95, 0.96, 0.98),
    )
    lamps: tuple[Lamp, ...] = ()
    ceiling: float | None = None
    """[m] height of an indoor ceiling over the whole ground, or None"""
    reflectance: float = 0.0
    """ground material reflectance (garage floors, wet ground)"""
    specular: float = 0.05
    paint_rgb: dict[str, tuple[float, float, float]] = field(default_factory=dict)
    """paint colour per colour name when the world varies it (else ``sim.world.mjcf.LINE_RGB``)"""
    decorations: tuple[Paint, ...] = ()
    imaging: ImagingConfig = field(default_factory=ImagingConfig)


def ground_bounds(lot: Lot, margin: float = 15.0) -> tuple[float, float, float, float]:
    """The ground plane's rectangle [m]: everything plus ``margin``."""
    x0, y0, x1, y1 = lot.extent()
    return (x0 - margin, y0 - margin, x1 + margin, y1 + margin)


def _pick(options: tuple, weights: tuple | None, rng: np.random.Generator) -> str:
    """One of ``options`` (no draw when there is only one)."""
    if len(options) == 1:
        return options[0]
    p = None if weights is None else np.asarray(weights, float) / float(sum(weights))
    return str(options[int(rng.choice(len(options), p=p))])


PAINT_RGB: dict[str, tuple[float, float, float]] = {"white": (0.93, 0.93, 0.90), "yellow": (0.93, 0.76, 0.12)}
"""the lot's paint colours before fading"""


def resolve_appearance(params: AppearanceConfig, lot: Lot, rng: np.random.Generator) -> Appearance:
    """Draw the appearance of ``lot`` from ``params`` with ``rng``."""
    ground = _pick(params.ground, params.ground_weights, rng)
    lighting = _pick(params.lighting, params.lighting_weights, rng)
    lo, hi = params.sun_elevation_deg
    if params.randomize_sun:
        az = math.radians(float(rng.uniform(0.0, 360.0)))
        el = math.radians(float(rng.uniform(lo, hi)))
        inten = float(rng.uniform(*params.sun_intensity))
    else:
        az, el, inten = math.radians(params.sun_azimuth_deg), math.radians(lo), params.sun_intensity[0]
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
    tone = _range(params.ground_tone, rng)
    wet = params.wet_prob > 0 and bool(rng.random() < params.wet_prob)
    gb = ground_bounds(lot)
    tex = _texture(lot, params, rgb, gb, rng, ground, tone, wet) if params.asphalt_texture else None
    light = _lighting(params, lot, lighting, el, inten, rng)
    if lighting == "dusk":
        el = math.radians(float(rng.uniform(2.0, 10.0)))
    to_sun = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    casts = light.pop("shadows", True)
    shadows = params.shadows and casts
    if shadows and params.shadow_prob < 1.0:
        shadows = bool(rng.random() < params.shadow_prob)
    reflectance, specular = 0.0, 0.05
    if ground == "garage" or wet:
        reflectance = float(rng.uniform(*params.gloss))
        specular = float(rng.uniform(0.3, 0.6))
    paint_rgb: dict[str, tuple[float, float, float]] = {}
    if params.paint_jitter > 0:
        for name, base in PAINT_RGB.items():
            c = np.asarray(base) * (1.0 + rng.uniform(-1, 1) * params.paint_jitter)
            c += rng.uniform(-0.5, 0.5, 3) * params.paint_jitter
            paint_rgb[name] = tuple(float(v) for v in np.clip(c, 0.0, 1.0))
    if params.stub_prob > 0 and rng.random() < params.stub_prob:
        for m in lot.markings:
            if "-sep" in m.id and m.length > 2.5:
                keep = float(rng.uniform(0.35, 1.0))
                gaps[m.id] = ((keep, m.length - keep),)
    decorations = _decorations(params, lot, paint_rgb or PAINT_RGB, rng)
    return Appearance(
        -to_sun,
        light.pop("sun_diffuse", inten),
        light.pop("ambient", params.ambient),
        shadows,
        params.shadowsize,
        params.sky,
        tuple(float(c) for c in rgb),
        tex,
        gb,
        fade,
        gaps,
        ground=ground,
        lighting=lighting,
        reflectance=reflectance,
        specular=specular,
        paint_rgb=paint_rgb,
        decorations=decorations,
        imaging=params.imaging,
        **light,
    )


def _range(lo_hi: tuple[float, float], rng: np.random.Generator) -> float:
    """A uniform draw from (lo, hi); no draw when lo == hi."""
    lo, hi = lo_hi
    return float(lo) if lo == hi else float(rng.uniform(lo, hi))


def _lighting(
    p: AppearanceConfig, lot: Lot, lighting: str, el: float, inten: float, rng: np.random.Generator
) -> dict[str, Any]:
    """The light of one world besides the sun's direction: Appearance fields (``shadows`` False where the
    light casts none). ``sun`` with no ambient jitter draws nothing."""
    out: dict[str, Any] = {}
    if p.ambient_jitter > 0:
        out["ambient"] = float(np.clip(p.ambient + rng.uniform(-1, 1) * p.ambient_jitter, 0.05, 1.0))
    if lighting == "sun":
        return out
    x0, y0, x1, y1 = lot.bounds
    centre = ((x0 + x1) / 2, (y0 + y1) / 2)
    if lighting == "overcast":
        out.update(
            sun_diffuse=inten * float(rng.uniform(0.15, 0.4)),
            ambient=float(rng.uniform(0.5, 0.75)),
            sky_rgb=((0.70, 0.72, 0.75), (0.86, 0.87, 0.89)),
            shadows=False,
        )
        return out
    warm = (1.0, 0.74, 0.46)
    cool = (0.92, 0.96, 1.0)
    if lighting == "dusk":
        out.update(
            sun_diffuse=inten * float(rng.uniform(0.4, 0.75)),
            sun_rgb=(1.0, 0.62, 0.38),
            ambient=float(rng.uniform(0.12, 0.24)),
            ambient_rgb=(0.80, 0.85, 1.0),
            sky_rgb=((0.20, 0.18, 0.32), (0.95, 0.62, 0.42)),
            lamps=_lamp_grid(centre, 5.0, 6.0, 2, 3, warm if rng.random() < 0.6 else cool, p, rng, 0.6),
        )
        return out
    if lighting == "night":
        out.update(
            sun_diffuse=float(rng.uniform(0.0, 0.06)),
            sun_rgb=(0.7, 0.78, 1.0),
            ambient=float(rng.uniform(0.03, 0.1)),
            ambient_rgb=(0.75, 0.8, 1.0),
            sky_rgb=((0.01, 0.01, 0.03), (0.05, 0.05, 0.09)),
            lamps=_lamp_grid(centre, 5.0, 7.0, 2, 3, warm if rng.random() < 0.6 else cool, p, rng, 1.0),
            shadows=False,
        )
        return out
    # indoor: a ceiling, rows of ceiling lights, no sun
    ceiling = float(rng.uniform(2.8, 3.6))
    out.update(
        sun_diffuse=0.0,
        ambient=float(rng.uniform(0.15, 0.35)),
        sky_rgb=((0.3, 0.3, 0.3), (0.3, 0.3, 0.3)),
        ceiling=ceiling,
        lamps=_lamp_grid(
            centre, ceiling - 0.05, 6.0, 2, 3, cool if rng.random() < 0.7 else warm, p, rng, 0.8
        ),
        shadows=False,
    )
    return out


def _lamp_grid(
    centre,
    height: float,
    spacing: float,
    rows: int,
    cols: int,
    rgb,
    p: AppearanceConfig,
    rng: np.random.Generator,
    scale: float,
) -> tuple[Lamp, ...]:
    """rows × cols spot lights pointing down, ``spacing`` (± 30 %) apart around ``centre`` [m]."""
    s = spacing * float(rng.uniform(0.7, 1.3))
    out = []
    for r in range(rows):
        for c in range(cols):
            x = centre[0] + (c - (cols - 1) / 2) * s + float(rng.normal(0, 0.1 * s))
            y = centre[1] + (r - (rows - 1) / 2) * s + float(rng.normal(0, 0.1 * s))
            k = scale * _range(p.lamp_intensity, rng)
            out.append(
                Lamp((x, y, height), (0.0, 0.0, -1.0), tuple(k * v for v in rgb), float(rng.uniform(45, 70)))
            )
    return tuple(out[:MAX_LAMPS])


def lamp_positions(appearance: Appearance, centre: tuple[float, float]) -> np.ndarray:
    """(K,3) positions [m, map] of the lamps moved as one pattern so that it is centred on ``centre``
    (a camera far from the lot's centre still sees lamps: the renderer lights only a few sources)."""
    if not appearance.lamps:
        return np.zeros((0, 3))
    pos = np.array([lp.pos for lp in appearance.lamps], dtype=float)
    shift = np.r_[np.asarray(centre, float) - pos[:, :2].mean(axis=0), 0.0]
    return pos + shift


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


# ------------------------------------------------------------------------------------------ decorations
# seven-segment strokes in a unit digit box (x right 0..0.5, y up 0..1): a top, b/c right, d bottom, e/f
# left, g middle
_SEGMENTS = {
    "a": ((0.0, 1.0), (0.5, 1.0)),
    "b": ((0.5, 1.0), (0.5, 0.5)),
    "c": ((0.5, 0.5), (0.5, 0.0)),
    "d": ((0.0, 0.0), (0.5, 0.0)),
    "e": ((0.0, 0.5), (0.0, 0.0)),
    "f": ((0.0, 1.0), (0.0, 0.5)),
    "g": ((0.0, 0.5), (0.5, 0.5)),
}
_DIGITS = ("abcdef", "bc", "abged", "abgcd", "fgbc", "afgcd", "afgedc", "abc", "abcdefg", "abcdfg")


def _decorations(
    p: AppearanceConfig, lot: Lot, paint: dict[str, tuple[float, float, float]], rng: np.random.Generator
) -> tuple[Paint, ...]:
    """Paint that is not a lot marking: corner bars, stall numbers, arrows, hatching, crosswalks."""
    out: list[Paint] = []

    def add(a, b, w, rgb):
        a, b = np.asarray(a, float), np.asarray(b, float)
        if np.linalg.norm(b - a) > 0.02:
            out.append(Paint((float(a[0]), float(a[1])), (float(b[0]), float(b[1])), float(w), rgb))

    def colour(name: str):
        f = float(rng.uniform(*p.wear_fade))
        return tuple(float(v) for v in (1 - f) * np.asarray(paint[name]) + f * np.asarray(p.asphalt_rgb))

    if p.corner_marks > 0:
        by_id = {m.id: m for m in lot.markings}
        for m in lot.markings:
            if "-sep" not in m.id or rng.random() >= p.corner_marks:
                continue
            rgb = colour(m.color)
            partner = by_id.get(m.id + "b")
            if partner is not None:  # U: a bar closing the double pair at the entrance
                add(m.p0, partner.p0, m.width, rgb)
                continue
            half = float(rng.uniform(0.25, 0.6))
            u = np.array([1.0, 0.0])  # rows run along x: the entrance line is along x
            kind = rng.random()
            for end in (m.p0, m.p1) if rng.random() < 0.5 else (m.p0,):
                if kind < 0.6:  # T
                    add(end - half * u, end + half * u, m.width, rgb)
                else:  # L
                    add(end, end + float(rng.choice([-1.0, 1.0])) * half * u, m.width, rgb)
    occupied = {v.spot_id for v in lot.vehicles}
    for s in lot.spots:
        if p.stall_numbers > 0 and rng.random() < p.stall_numbers:
            _number(s, int(rng.integers(1, 100)), float(rng.uniform(0.35, 0.6)), colour("white"), add, rng)
        if p.hatching > 0 and s.id not in occupied and rng.random() < p.hatching:
            _hatch(
                s.polygon,
                float(rng.uniform(0.45, 0.8)),
                float(rng.uniform(0.08, 0.15)),
                colour(lot.params.line_color),
                add,
                rng,
            )
    route = np.asarray(lot.route, float)
    for k in range(len(route)):
        a, b = route[k], route[(k + 1) % len(route)]
        length = float(np.linalg.norm(b - a))
        if length < 8.0:
            continue
        u = (b - a) / length
        n = np.array([-u[1], u[0]])
        if p.arrows > 0 and rng.random() < p.arrows:
            c = a + u * float(rng.uniform(3.0, length - 3.0)) + n * float(rng.normal(0, 0.5))
            shaft, w = float(rng.uniform(1.4, 2.6)), float(rng.uniform(0.12, 0.2))
            tip = c + u * shaft / 2
            add(c - u * shaft / 2, tip, w, colour("white"))
            head = float(rng.uniform(0.5, 0.8))
            for sgn in (-1.0, 1.0):
                ang = math.radians(145.0) * sgn
                d = np.array(
                    [u[0] * math.cos(ang) - u[1] * math.sin(ang), u[0] * math.sin(ang) + u[1] * math.cos(ang)]
                )
                add(tip, tip + head * d, w, colour("white"))
        if p.crosswalks > 0 and rng.random() < p.crosswalks:
            c = a + u * float(rng.uniform(3.0, length - 3.0))
            stripe_w, gap = float(rng.uniform(0.3, 0.5)), float(rng.uniform(0.35, 0.6))
            long = float(rng.uniform(2.0, 3.0))
            n_str = int(rng.integers(4, 8))
            rgb = colour("white" if rng.random() < 0.8 else "yellow")
            for j in range(n_str):
                off = (j - (n_str - 1) / 2) * (stripe_w + gap)
                add(c + n * off - u * long / 2, c + n * off + u * long / 2, stripe_w, rgb)
    return tuple(out)


def _number(spot, value: int, height: float, rgb, add, rng: np.random.Generator) -> None:
    """A stall number painted inside the stall near its entrance, read from the aisle."""
    e0, e1 = np.asarray(spot.entrance, float)
    axis = np.asarray(spot.axis, float)
    up = axis  # digits' up: into the stall
    right = np.array([up[1], -up[0]])
    if np.dot(right, e1 - e0) < 0:
        right = -right
    base = (e0 + e1) / 2 + axis * float(rng.uniform(0.4, 1.0))
    w = float(rng.uniform(0.05, 0.08))
    text = str(value)
    dw = 0.5 * height
    x0 = -(len(text) * dw + (len(text) - 1) * 0.3 * dw) / 2
    for i, ch in enumerate(text):
        ox = x0 + i * 1.3 * dw
        for seg in _DIGITS[int(ch)]:
            (ax, ay), (bx, by) = _SEGMENTS[seg]
            pa = base + right * (ox + ax * height) + up * (ay * height)
            pb = base + right * (ox + bx * height) + up * (by * height)
            add(pa, pb, w, rgb)


def _hatch(polygon: np.ndarray, spacing: float, width: float, rgb, add, rng: np.random.Generator) -> None:
    """Diagonal stripes ``spacing`` apart inside ``polygon`` (inset by 0.15 m), at ±45° to its edges."""
    from shapely.geometry import LineString, Polygon

    poly = Polygon(polygon).buffer(-0.15)
    if poly.is_empty or poly.area < 1.0:
        return
    edge = np.asarray(polygon[1], float) - np.asarray(polygon[0], float)
    ang = math.atan2(edge[1], edge[0]) + math.radians(45.0 if rng.random() < 0.5 else -45.0)
    u = np.array([math.cos(ang), math.sin(ang)])
    n = np.array([-u[1], u[0]])
    c = np.asarray(poly.centroid.coords[0])
    r = math.sqrt(poly.area) * 2.0
    for k in range(-int(r / spacing), int(r / spacing) + 1):
        off = c + n * k * spacing
        seg = LineString([off - u * r, off + u * r]).intersection(poly)
        if seg.geom_type == "LineString" and not seg.is_empty:
            (ax, ay), (bx, by) = seg.coords[0], seg.coords[-1]
            add((ax, ay), (bx, by), width, rgb)


# ------------------------------------------------------------------------------------------ ground texture
def _noise(shape: tuple[int, int], cells: int, rng: np.random.Generator) -> np.ndarray:
    """Smooth value noise in [-1, 1] with ~``cells`` features along the longer side."""
    import cv2

    h, w = shape
    gh, gw = max(2, int(cells * h / max(h, w)) + 1), max(2, int(cells * w / max(h, w)) + 1)
    grid = rng.uniform(-1.0, 1.0, (gh, gw)).astype(np.float32)
    return cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)


_PAVER_RGB = (
    (0.50, 0.50, 0.50),
    (0.58, 0.33, 0.27),
    (0.66, 0.59, 0.47),
    (0.32, 0.32, 0.33),
    (0.62, 0.62, 0.58),
)
_GARAGE_RGB = (
    (0.55, 0.55, 0.55),
    (0.70, 0.70, 0.68),
    (0.42, 0.50, 0.45),
    (0.45, 0.50, 0.56),
    (0.52, 0.38, 0.33),
)


def _joints(coord: np.ndarray, spacing: float, offset: float, width: float, px: float) -> np.ndarray:
    """Share [0, 1] of each pixel covered by joints ``width`` [m] wide every ``spacing`` [m] along
    ``coord`` [m] (pixel size ``px`` [m])."""
    f = np.mod(coord - offset, spacing)
    d = np.minimum(f, spacing - f)
    return np.clip((width / 2 + px / 2 - d) / px, 0.0, min(1.0, width / px))


def _paved(
    ground: str,
    rgb: np.ndarray,
    tone: float,
    p: AppearanceConfig,
    xs,
    ys,
    px: float,
    grain: np.ndarray,
    rng: np.random.Generator,
) -> np.ndarray:
    """(h,w,3) float base colour of the paved area for a non-default ground (``xs``, ``ys``: pixel
    centres [m], broadcastable to (h,w); ``grain``: the asphalt grain noise of the area)."""
    h, w = grain.shape
    if ground == "asphalt":
        img = (rgb * tone)[None, None, :] * (1.0 + 0.10 * grain[..., None])
        if p.aggregate > 0:
            speck = rng.random((h, w), dtype=np.float32)
            k = p.aggregate * float(rng.uniform(0.3, 1.0))
            img *= (1.0 + k * 0.5 * ((speck > 0.97).astype(np.float32) - (speck < 0.03)))[..., None]
        return img
    low = _noise((h, w), 8, rng)
    if ground == "concrete":
        base = np.array([0.58, 0.57, 0.54]) * tone * float(rng.uniform(0.75, 1.15))
        img = base[None, None, :] * (1.0 + 0.07 * low[..., None] + 0.05 * grain[..., None])
        sx, sy = float(rng.uniform(*p.slab_size)), float(rng.uniform(*p.slab_size))
        jw = float(rng.uniform(0.01, 0.03))
        cov = np.maximum(
            _joints(xs, sx, rng.uniform(0, sx), jw, px), _joints(ys, sy, rng.uniform(0, sy), jw, px)
        )
        slab = (np.floor(xs / sx) * 7919 + np.floor(ys / sy) * 104729).astype(np.int64) % 97
        table = rng.uniform(-0.06, 0.06, 97).astype(np.float32)
        img *= (1.0 + table[slab])[..., None]
        return img * (1.0 - float(rng.uniform(0.3, 0.6)) * cov)[..., None]
    if ground == "pavers":
        base = np.asarray(_PAVER_RGB[int(rng.integers(0, len(_PAVER_RGB)))]) * tone
        length = float(rng.uniform(*p.paver_size))
        bw = length * float(rng.choice([0.5, 1.0]))
        oy = float(rng.uniform(0, bw))
        j = np.floor((ys - oy) / bw)
        xr = xs + np.mod(j, 2) * length / 2
        i = np.floor(xr / length)
        jw = float(rng.uniform(0.005, 0.012))
        cov = np.maximum(_joints(xr, length, 0.0, jw, px), _joints(ys, bw, oy, jw, px))
        table = rng.uniform(-0.12, 0.12, 101).astype(np.float32)
        tone_b = table[(i.astype(np.int64) * 7919 + j.astype(np.int64) * 104729) % 101]
        img = base[None, None, :] * (
            1.0 + tone_b[..., None] + 0.06 * grain[..., None] + 0.05 * low[..., None]
        )
        joint = float(rng.choice([0.45, 1.35]))  # dark dirt or light sand in the joints
        return img * (1.0 + (joint - 1.0) * cov)[..., None]
    base = np.asarray(_GARAGE_RGB[int(rng.integers(0, len(_GARAGE_RGB)))]) * tone
    return base[None, None, :] * (1.0 + 0.04 * low[..., None] + 0.02 * grain[..., None])


def _texture(
    lot: Lot,
    p: AppearanceConfig,
    rgb: np.ndarray,
    gb,
    rng: np.random.Generator,
    ground: str = "asphalt",
    tone: float = 1.0,
    wet: bool = False,
) -> np.ndarray:
    """Ground texture: grass/concrete outside, the ground material inside the paved area, stains, cracks,
    patches, tyre marks, leaves, puddles."""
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
    outside = np.array([0.42, 0.47, 0.36]) if ground != "garage" else np.array([0.40, 0.40, 0.40])
    img = outside[None, None, :] * (1.0 + 0.08 * grain[..., None])
    bx0, by0, bx1, by1 = lot.bounds
    c0, r0 = px(bx0, by1)
    c1, r1 = px(bx1, by0)
    c0, r0, c1, r1 = int(round(c0)), int(round(r0)), int(round(c1)), int(round(r1))
    if ground == "asphalt" and tone == 1.0 and p.aggregate == 0:
        img[r0:r1, c0:c1] = rgb[None, None, :] * (1.0 + 0.10 * grain[r0:r1, c0:c1, None])
    else:
        xs = (gx0 + (np.arange(c0, c1, dtype=np.float32) + 0.5) / sx)[None, :]
        ys = (gy1 - (np.arange(r0, r1, dtype=np.float32) + 0.5) / sy)[:, None]
        img[r0:r1, c0:c1] = _paved(ground, rgb, tone, p, xs, ys, 1.0 / sx, grain[r0:r1, c0:c1], rng)
    img = np.clip(img, 0.0, 1.0)
    area = (bx1 - bx0) * (by1 - by0)
    if p.stains:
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
        n = int(rng.poisson(p.crack_density * area / 100.0))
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
    if p.patch_density > 0:  # repair patches: rectangles of fresher (darker) or older (lighter) surface
        for _ in range(int(rng.poisson(p.patch_density * area / 100.0))):
            x, y = rng.uniform(bx0, bx1), rng.uniform(by0, by1)
            a, b = rng.uniform(0.5, 3.5, 2)
            (ca, ra), (cb, rb) = px(x - a / 2, y + b / 2), px(x + a / 2, y - b / 2)
            sl = np.s_[max(0, int(ra)) : max(0, int(rb)), max(0, int(ca)) : max(0, int(cb))]
            img[sl] *= float(rng.choice([rng.uniform(0.55, 0.85), rng.uniform(1.1, 1.35)]))
    if p.tyre_mark_density > 0:  # dark arcs in pairs, a track apart
        layer = np.zeros((h, w), np.float32)
        for _ in range(int(rng.poisson(p.tyre_mark_density * area / 100.0))):
            x, y = rng.uniform(bx0, bx1), rng.uniform(by0, by1)
            ang, curv = rng.uniform(0, 2 * math.pi), rng.normal(0, 0.15)
            length, track = rng.uniform(2.0, 6.0), rng.uniform(1.4, 1.7)
            s = np.linspace(0, length, 20)
            th = ang + curv * s
            cx, cy = x + np.cumsum(np.cos(th)) * length / 20, y + np.cumsum(np.sin(th)) * length / 20
            for side in (-0.5, 0.5):
                ox, oy = -np.sin(th) * track * side, np.cos(th) * track * side
                poly = np.array([px(a, b) for a, b in zip(cx + ox, cy + oy)], np.int32)
                cv2.polylines(layer, [poly], False, float(rng.uniform(0.15, 0.4)), max(1, int(0.18 * sx)))
        img *= (1.0 - cv2.GaussianBlur(layer, (0, 0), 1.0))[..., None]
    if p.leaf_density > 0:  # clusters of small leaves, brown to green to yellow
        for _ in range(int(rng.poisson(p.leaf_density * area / 100.0))):
            x, y = rng.uniform(bx0, bx1), rng.uniform(by0, by1)
            for _ in range(int(rng.integers(3, 25))):
                c, r = px(x + rng.normal(0, 0.6), y + rng.normal(0, 0.6))
                col = np.array(
                    [(0.45, 0.28, 0.12), (0.6, 0.45, 0.1), (0.35, 0.42, 0.15), (0.7, 0.55, 0.2)][
                        int(rng.integers(0, 4))
                    ]
                )
                size = max(1, int(rng.uniform(0.02, 0.05) * sx))
                cv2.ellipse(
                    img,
                    (int(c), int(r)),
                    (size, max(1, size // 2)),
                    float(rng.uniform(0, 180)),
                    0,
                    360,
                    tuple(float(v) for v in col * rng.uniform(0.8, 1.2)),
                    -1,
                )
    if wet:  # darker ground, puddles darker still
        puddles = np.clip((_noise((h, w), 40, rng) - 0.3) * 4.0, 0.0, 1.0)
        img *= (float(rng.uniform(0.55, 0.8)) * (1.0 - 0.35 * puddles))[..., None]
    return (np.clip(img, 0, 1) * 255).round().astype(np.uint8)


# ------------------------------------------------------------------------------------------ imaging
@dataclass(frozen=True)
class Imaging:
    """One frame's drawn imaging effects (see :class:`ImagingConfig`)."""

    target: float = 0.0
    exposure: float = 1.0
    gamma: float = 1.0
    wb: tuple[float, float, float] = (1.0, 1.0, 1.0)
    noise_std: float = 0.0
    blur_px: float = 0.0
    blur_angle: float = 0.0
    vignetting: float = 0.0
    jpeg_quality: int = 100

    @property
    def identity(self) -> bool:
        return self == Imaging()


def draw_imaging(p: ImagingConfig, rng: np.random.Generator) -> Imaging:
    """The imaging effects of one frame (no draw for a switched-off effect)."""
    exp = p.exposure
    exposure = 1.0 if exp == (1.0, 1.0) else float(np.exp(rng.uniform(np.log(exp[0]), np.log(exp[1]))))
    wb = (1.0, 1.0, 1.0)
    if p.white_balance > 0:
        wb = tuple(float(v) for v in 1.0 + rng.uniform(-1, 1, 3) * p.white_balance)
    blur = _range(p.motion_blur_px, rng)
    return Imaging(
        target=_range(p.auto_exposure, rng),
        exposure=exposure,
        gamma=_range(p.gamma, rng),
        wb=wb,
        noise_std=_range(p.noise_std, rng),
        blur_px=blur,
        blur_angle=float(rng.uniform(0, math.pi)) if blur > 0 else 0.0,
        vignetting=_range(p.vignetting, rng),
        jpeg_quality=int(round(_range(tuple(float(v) for v in p.jpeg_quality), rng))),
    )


def apply_imaging(rgb: np.ndarray, im: Imaging, rng: np.random.Generator) -> np.ndarray:
    """(H,W,3) uint8 RGB through one frame's imaging: motion blur, auto-exposure (a gain that brings the
    mean of the lit pixels to the drawn level, at most 12×), exposure and tone curve, white balance,
    vignetting, sensor noise, then JPEG compression. The image's geometry is unchanged (labels stay
    valid)."""
    import cv2

    if im.identity:
        return rgb
    img = rgb.astype(np.float32) / 255.0
    if im.blur_px >= 1.0:
        n = int(math.ceil(im.blur_px)) | 1
        k = np.zeros((n, n), np.float32)
        c = n // 2
        d = np.array([math.cos(im.blur_angle), math.sin(im.blur_angle)]) * im.blur_px / 2
        cv2.line(
            k,
            (int(round(c - d[0])), int(round(c - d[1]))),
            (int(round(c + d[0])), int(round(c + d[1]))),
            1.0,
            1,
        )
        img = cv2.filter2D(img, -1, k / max(k.sum(), 1e-6))
    gain = im.exposure
    if im.target > 0:
        lit = img.max(axis=2) > 2.0 / 255.0
        mean = float(img[lit].mean()) * 255.0 if lit.any() else 1.0
        gain *= float(np.clip(im.target / max(mean, 1.0), 0.3, 12.0))
    img = np.power(np.clip(img * gain, 0.0, 1.0), im.gamma)
    img *= np.asarray(im.wb, np.float32)[None, None, :]
    if im.vignetting > 0:
        h, w = img.shape[:2]
        rx = ((np.arange(w, dtype=np.float32) - w / 2) / (w / 2)) ** 2
        ry = ((np.arange(h, dtype=np.float32) - h / 2) / (h / 2)) ** 2
        img *= (1.0 - np.float32(im.vignetting / 2.0) * (ry[:, None] + rx[None, :]))[..., None]
    if im.noise_std > 0:
        img += rng.standard_normal(img.shape, dtype=np.float32) * np.float32(im.noise_std / 255.0)
    out = (np.clip(img, 0, 1) * 255).round().astype(np.uint8)
    if im.jpeg_quality < 100:
        ok, buf = cv2.imencode(".jpg", out[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, im.jpeg_quality])
        if ok:
            out = cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1].copy()
    return out
