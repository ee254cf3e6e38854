"""Domain randomisation: every ground, lighting, decoration and imaging effect is drawn, seeded, and
validated; the default and hard presets draw what they did."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from sim.world.appearance import (
    GROUNDS,
    LIGHTINGS,
    MAX_LAMPS,
    AppearanceConfig,
    ImagingConfig,
    apply_imaging,
    draw_imaging,
    lamp_positions,
    resolve_appearance,
)
from sim.world.lot import LotConfig, generate_lot

FAST = dict(texture_px_per_m=8.0)  # the random preset's 40 px/m is slow for a test


def _lot(seed=0, **kw):
    p = dict(layout="perpendicular", rows=2, spots_per_row=5, occupancy=0.4, double_lines=True)
    p.update(kw)
    return generate_lot(LotConfig(**p), np.random.default_rng(seed))


def test_random_preset_draws_every_ground_and_lighting_with_their_parts():
    lot = _lot()
    seen_g, seen_l = set(), set()
    for seed in range(40):
        p = AppearanceConfig(preset="random", **FAST)
        a = resolve_appearance(p, lot, np.random.default_rng(seed))
        seen_g.add(a.ground)
        seen_l.add(a.lighting)
        assert len(a.lamps) <= MAX_LAMPS
        assert (a.ceiling is not None) == (a.lighting == "indoor")
        assert bool(a.lamps) == (a.lighting in ("dusk", "night", "indoor"))
        if a.lighting == "night":
            assert a.ambient < 0.15 and a.sun_diffuse < 0.1
        if a.ground == "garage":
            assert a.reflectance > 0
        x0, y0, x1, y1 = lot.bounds
        for d in a.decorations:
            assert x0 - 1 <= min(d.p0[0], d.p1[0]) and max(d.p0[0], d.p1[0]) <= x1 + 1
            assert y0 - 1 <= min(d.p0[1], d.p1[1]) and max(d.p0[1], d.p1[1]) <= y1 + 1
    assert seen_g == set(GROUNDS) and seen_l == set(LIGHTINGS)


def test_one_option_is_a_fixed_choice_and_a_field_at_a_time_can_be_swept():
    lot = _lot()
    for g in GROUNDS:
        a = resolve_appearance(AppearanceConfig(ground=(g,), **FAST), lot, np.random.default_rng(1))
        assert a.ground == g and a.lighting == "sun" and not a.decorations
    a = resolve_appearance(AppearanceConfig(lighting=("night",), **FAST), lot, np.random.default_rng(1))
    assert a.lighting == "night" and len(a.lamps) == MAX_LAMPS
    p = AppearanceConfig(
        stall_numbers=1.0, arrows=1.0, crosswalks=1.0, corner_marks=1.0, hatching=1.0, **FAST
    )
    a = resolve_appearance(p, lot, np.random.default_rng(2))
    assert len(a.decorations) > 3 * len(lot.spots)


def test_textures_differ_by_ground_and_repeat_for_a_seed():
    lot = _lot()
    tex = {}
    for g in GROUNDS:
        p = AppearanceConfig(ground=(g,), stains=False, cracks=False, **FAST)
        a = resolve_appearance(p, lot, np.random.default_rng(3))
        b = resolve_appearance(p, lot, np.random.default_rng(3))
        assert np.array_equal(a.texture, b.texture)
        tex[g] = a.texture.astype(float)
    for g in GROUNDS[1:]:
        assert np.abs(tex[g] - tex["asphalt"]).mean() > 5
    # concrete has straight dark joints: some texture column is clearly darker than its neighbours
    cols = tex["concrete"].mean(axis=(0, 2))
    assert (cols[1:-1] < np.minimum(cols[:-2], cols[2:]) - 3).any()


def test_stubs_leave_both_ends_of_each_separator_only():
    lot = _lot()
    p = AppearanceConfig(stub_prob=1.0, line_wear=False, **FAST)
    a = resolve_appearance(p, lot, np.random.default_rng(4))
    seps = [m for m in lot.markings if "-sep" in m.id]
    assert seps
    for m in seps:
        ((s0, s1),) = a.marking_gaps[m.id]
        assert 0.35 <= s0 <= 1.0 and s1 == pytest.approx(m.length - s0)


def test_lamps_move_as_one_pattern():
    lot = _lot()
    a = resolve_appearance(AppearanceConfig(lighting=("night",), **FAST), lot, np.random.default_rng(5))
    pos = lamp_positions(a, (100.0, -20.0))
    assert pos[:, :2].mean(axis=0) == pytest.approx([100.0, -20.0])
    base = np.array([lp.pos for lp in a.lamps])
    assert np.allclose(np.diff(pos, axis=0), np.diff(base, axis=0))


def test_bad_values_are_rejected():
    with pytest.raises(ValidationError, match="ground_weights"):
        AppearanceConfig(ground=("asphalt", "pavers"), ground_weights=(1.0,))
    with pytest.raises(ValidationError):
        AppearanceConfig(ground=("lava",))
    with pytest.raises(ValidationError, match="ground_tone"):
        AppearanceConfig(ground_tone=(1.5, 0.5))
    with pytest.raises(ValidationError, match="jpeg_quality"):
        ImagingConfig(jpeg_quality=(0, 50))
    with pytest.raises(ValidationError, match="exposure"):
        ImagingConfig(exposure=(2.0, 1.0))
    with pytest.raises(ValidationError, match=r"distortion_k1: -0\.6 is no lens"):
        ImagingConfig(distortion_k1=(-0.6, 0.0))  # no ray for the wide training views' corners
    with pytest.raises(ValidationError, match="distortion_k1"):
        ImagingConfig(distortion_k1=(0.1, -0.1))


def test_imaging_keeps_geometry_and_does_what_it_says():
    rng = np.random.default_rng(6)
    img = np.full((48, 64, 3), 60, np.uint8)
    img[:, 30:34] = 220
    off = draw_imaging(ImagingConfig(), rng)
    assert off.identity and apply_imaging(img, off, rng) is img
    ae = draw_imaging(ImagingConfig(auto_exposure=(120.0, 120.0)), rng)
    out = apply_imaging(img, ae, rng)
    assert out.shape == img.shape and abs(out.mean() - 120) < 8
    assert out[:, 31].mean() > out[:, 10].mean() + 50  # still a bright stripe, same place
    p = AppearanceConfig(preset="random").imaging
    for _ in range(5):
        im = draw_imaging(p, rng)
        out = apply_imaging(img, im, rng)
        assert out.shape == img.shape and out.dtype == np.uint8
        assert 0.7 <= im.exposure <= 1.4 and 35 <= im.jpeg_quality <= 100
