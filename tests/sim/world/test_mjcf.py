"""Lot → MuJoCo world: compiles and steps with the robot, is deterministic, and agrees with the GT."""

from __future__ import annotations

import math
import warnings

import mujoco
import numpy as np
import pytest

from mapping import geojson
from mapping.geo import LocalProjection
from robot.config import RobotConfig
from sim.world.appearance import AppearanceConfig, preset, resolve_appearance
from sim.world.groundtruth import groundtruth_collection
from sim.world.lot import LotConfig, generate_lot
from sim.world.mjcf import GROUND_GRID, GROUND_GRID_FINE, MARKING_GROUP, MARKING_TOP, world_spec

LAYOUTS = ["perpendicular", "angled", "parallel", "cluster2x2", "mixed"]
PROJ = LocalProjection(43.4723, -80.5449)


def _build(layout="perpendicular", seed=0, app=None, robot=True, **lot_kw):
    kw = dict(layout=layout, rows=2, spots_per_row=4, occupancy=0.75)
    kw.update(lot_kw)
    lot_rng, app_rng = np.random.default_rng(seed).spawn(2)
    lot = generate_lot(LotConfig(**kw), lot_rng)
    appearance = resolve_appearance(app or AppearanceConfig(texture_px_per_m=4.0), lot, app_rng)
    spec = world_spec(lot, appearance, RobotConfig() if robot else None)
    return lot, appearance, spec


def _names(model, obj, n):
    return [mujoco.mj_id2name(model, obj, i) or "" for i in range(n)]


@pytest.mark.parametrize("layout", LAYOUTS)
def test_compiles_and_steps_one_second_without_warnings(layout):
    for seed in (0, 1):
        lot, _, spec = _build(layout, seed)
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # a compiler warning (the robot's or the lot's) fails the test
            model = spec.compile()
        data = mujoco.MjData(model)
        mujoco.mj_step(model, data, int(round(1.0 / model.opt.timestep)))
        assert all(w.number == 0 for w in data.warning), [w.number for w in data.warning]
        assert np.all(np.isfinite(data.qpos))
        bodies = _names(model, mujoco.mjtObj.mjOBJ_BODY, model.nbody)
        assert "spr/chassis" in bodies
        # the robot stands at the start pose (within wheel settling)
        bid = bodies.index("spr/chassis")
        assert np.allclose(data.xpos[bid][:2], [lot.start.x, lot.start.y], atol=0.02)


def test_same_seed_byte_identical_xml_different_seed_differs():
    a = _build("mixed", 3, rows=3)[2].to_xml()
    b = _build("mixed", 3, rows=3)[2].to_xml()
    c = _build("mixed", 4, rows=3)[2].to_xml()
    assert a == b and a != c
    ta = _build("mixed", 3, rows=3)[2].assets
    tb = _build("mixed", 3, rows=3)[2].assets
    assert ta == tb and set(ta) == {"asphalt.png"}


def test_xml_on_disk_is_self_contained(tmp_path):
    from sim.world.mjcf import write_world

    _, _, spec = _build("angled", 2)
    path = write_world(tmp_path, spec)
    model = mujoco.MjModel.from_xml_path(str(path))
    assert model.ngeom == spec.compile().ngeom and model.ntex >= 2
    assert not list(tmp_path.glob("*.part"))


def _yaw_from_quat(q):
    return math.atan2(2 * (q[0] * q[3] + q[1] * q[2]), 1 - 2 * (q[2] ** 2 + q[3] ** 2))


@pytest.mark.parametrize("layout", LAYOUTS)
def test_groundtruth_agrees_with_compiled_model_within_1mm(layout):
    app = AppearanceConfig(preset="hard", texture_px_per_m=4.0)  # heavy wear: many split markings
    lot, _appearance, spec = _build(layout, 5, app=app, double_lines=layout == "perpendicular")
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    _, feats = geojson.read_collection(groundtruth_collection(lot, PROJ))
    gt_marks = {f.id: f for f in feats if f.kind == "marking"}
    gt_veh = {f.id: f for f in feats if f.kind == "vehicle"}
    geoms = _names(model, mujoco.mjtObj.mjOBJ_GEOM, model.ngeom)

    is_marking = np.array([n.startswith("marking/") for n in geoms])
    assert (is_marking == (model.geom_group == MARKING_GROUP)).all()  # the markings' group holds them alone
    pieces: dict[str, list[tuple[int, np.ndarray, np.ndarray, float]]] = {}
    for gid, name in enumerate(geoms):
        if not is_marking[gid]:
            continue
        parts = name.split("/")
        k = int(parts[2]) if len(parts) == 3 else -1
        c = data.geom_xpos[gid]
        u = data.geom_xmat[gid].reshape(3, 3)[:, 0]
        half = model.geom_size[gid]
        assert model.geom_contype[gid] == 0 and model.geom_conaffinity[gid] == 0
        assert c[2] + half[2] == pytest.approx(MARKING_TOP, abs=1e-6) and c[2] - half[2] > 0
        a, b = c[:2] - half[0] * u[:2], c[:2] + half[0] * u[:2]
        pieces.setdefault(parts[1], []).append((k, a, b, 2 * half[1]))
    assert set(pieces) == set(gt_marks)
    n_split = 0
    for mid, ps in pieces.items():
        p0, p1 = gt_marks[mid].geometry
        width = gt_marks[mid].properties["width_m"]
        d = (p1 - p0) / np.linalg.norm(p1 - p0)
        nrm = np.array([-d[1], d[0]])
        ps.sort(key=lambda t: t[0])
        if len(ps) > 1:
            n_split += 1
            assert [t[0] for t in ps] == list(range(len(ps)))
        else:
            assert ps[0][0] == -1
        ends = []
        for _, a, b, w in ps:
            assert w == pytest.approx(width, abs=1e-3)
            for q in (a, b):
                assert abs((q - p0) @ nrm) < 1e-3  # on the GT centre line
            sa, sb = sorted(((a - p0) @ d, (b - p0) @ d))
            ends.append((sa, sb))
        assert ends[0][0] == pytest.approx(0.0, abs=1e-3)
        assert ends[-1][1] == pytest.approx(np.linalg.norm(p1 - p0), abs=1e-3)
        assert all(ends[i][1] < ends[i + 1][0] for i in range(len(ends) - 1))
    assert n_split > 0

    bodies = _names(model, mujoco.mjtObj.mjOBJ_BODY, model.nbody)
    veh_bodies = [b for b in bodies if b.startswith("vehicle/")]
    assert {b.split("/")[1] for b in veh_bodies} == set(gt_veh)
    for name in veh_bodies:
        vid = name.split("/")[1]
        bid = bodies.index(name)
        gid = geoms.index(f"vehicle/{vid}/body")
        assert model.geom_bodyid[gid] == bid
        half = model.geom_size[gid]
        c = data.xpos[bid][:2]
        yaw = _yaw_from_quat(data.xquat[bid])
        cs, sn = math.cos(yaw), math.sin(yaw)
        corners = np.array(
            [
                c + [cs * x - sn * y, sn * x + cs * y]
                for x, y in [
                    (-half[0], -half[1]),
                    (half[0], -half[1]),
                    (half[0], half[1]),
                    (-half[0], half[1]),
                ]
            ]
        )
        gt = gt_veh[vid].geometry
        dist = np.linalg.norm(corners[:, None, :] - gt[None, :, :], axis=2).min(axis=1)
        assert dist.max() < 1e-3, (vid, dist)
        plates = [g for g in geoms if g.startswith(f"vehicle/{vid}/plate")]
        assert sorted(plates) == [f"vehicle/{vid}/plate/back", f"vehicle/{vid}/plate/front"]


def test_structure_geoms_are_named_by_kind():
    lot, _, spec = _build("mixed", 1, rows=3, trees=True, robot=False)
    model = spec.compile()
    geoms = set(_names(model, mujoco.mjtObj.mjOBJ_GEOM, model.ngeom))
    assert "static/ground/0" in geoms
    for s in lot.statics:
        assert f"static/{s.kind}/{s.id}" in geoms
    assert all(g.split("/")[0] in ("static", "marking", "vehicle") for g in geoms)


def test_appearance_switches_reach_the_model():
    base = AppearanceConfig(
        texture_px_per_m=4.0,
        randomize_sun=False,
        sun_azimuth_deg=90.0,
        sun_elevation_deg=(30.0, 40.0),
        shadows=True,
    )
    _, _, spec = _build(app=base, robot=False)
    m = spec.compile()
    lid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_LIGHT, "static/sun")
    d = m.light_dir[lid]
    assert m.light_type[lid] == mujoco.mjtLightType.mjLIGHT_DIRECTIONAL and m.light_castshadow[lid]
    assert math.degrees(math.asin(-d[2] / np.linalg.norm(d))) == pytest.approx(30.0, abs=1e-3)
    assert d[1] < 0 and abs(d[0]) < 1e-6  # the sun in the north shines southwards
    off = base.model_copy(
        update={
            "shadows": False,
            "asphalt_texture": False,
            "line_wear": False,
            "shadowsize": 1024,
            "sky": False,
        }
    )
    lot, _app, spec = _build(app=off, robot=False)
    m = spec.compile()
    assert not m.light_castshadow[lid] and m.vis.quality.shadowsize == 1024
    assert not spec.assets and m.ntex == 0
    geoms = _names(m, mujoco.mjtObj.mjOBJ_GEOM, m.ngeom)
    assert sum(g.startswith("marking/") for g in geoms) == len(lot.markings)
    hard = preset("hard")
    assert hard.sun_elevation_deg[1] <= 20.0 and hard.shadowsize == 2048 and hard.shadows
    tweaked = AppearanceConfig.model_validate({"preset": "hard", "shadows": False})
    assert tweaked.shadowsize == 2048 and not tweaked.shadows
    rng = np.random.default_rng(0)
    lot = generate_lot(LotConfig(rows=2, spots_per_row=4), rng)
    ha = resolve_appearance(
        AppearanceConfig(preset="hard", texture_px_per_m=4.0), lot, np.random.default_rng(1)
    )
    da = resolve_appearance(AppearanceConfig(texture_px_per_m=4.0), lot, np.random.default_rng(1))
    assert -ha.sun_dir[2] < math.sin(math.radians(20)) < -da.sun_dir[2]
    assert sum(len(g) for g in ha.marking_gaps.values()) > sum(len(g) for g in da.marking_gaps.values())
    assert ha.texture.mean() < da.texture.mean() + 5  # more stains, not brighter


def test_lean_geometry_for_a_4x16_lot():
    _, _, spec = _build("perpendicular", 0, rows=4, spots_per_row=16, occupancy=0.65, robot=False)
    model = spec.compile()
    assert model.ngeom <= 420


@pytest.mark.parametrize("lighting", ["sun", "night", "indoor"])
def test_randomised_worlds_compile_with_their_lamps_ceiling_and_decorations(lighting):
    from sim.sensors.labels import LabelClass, LabelMapper

    app = AppearanceConfig(
        preset="random", lighting=(lighting,), lighting_weights=None, texture_px_per_m=6.0, stall_numbers=1.0
    )
    lot, appearance, spec = _build("perpendicular", 3, app=app)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model = spec.compile()
    lights = _names(model, mujoco.mjtObj.mjOBJ_LIGHT, model.nlight)
    assert lights.count("static/sun") == 1
    assert sorted(n for n in lights if n.startswith("static/lamp/")) == sorted(
        f"static/lamp/{k}" for k in range(len(appearance.lamps))
    )
    geoms = _names(model, mujoco.mjtObj.mjOBJ_GEOM, model.ngeom)
    assert ("static/ceiling/0" in geoms) == (lighting == "indoor")
    deco = [g for g, n in enumerate(geoms) if n.startswith("marking/deco/")]
    assert len(deco) == len(appearance.decorations) > 0
    mapper = LabelMapper(model)
    for g in deco:
        assert model.geom_group[g] == MARKING_GROUP and model.geom_contype[g] == 0
        assert mapper.geom_class[g] == LabelClass.MARKING
    assert not any(m.id.startswith("deco") for m in lot.markings)  # paint, but not ground-truth lines


def test_coarse_ground_grid_renders_the_fine_grids_images():
    """In sunlight the ground plane drawn as 5 m squares gives the 0.1 m grid's images within a colour
    level or two and its depth within a millimetre; lamps and a reflective floor keep the fine grid (their
    light on the ground is computed per vertex)."""
    from sim.sensors.camera import CameraSensor

    app = AppearanceConfig(texture_px_per_m=8.0)
    cfg = RobotConfig()
    frames = []
    for grid in (GROUND_GRID_FINE, GROUND_GRID):
        _, appearance, spec = _build("perpendicular", 2, app=app)
        ground = spec.geom("static/ground/0")
        assert ground.size[2] == GROUND_GRID
        ground.size[2] = grid
        model = spec.compile()
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        for cam_cfg in cfg.sensors.cameras:
            cam = CameraSensor(model, cam_cfg.model_copy(update={"noise_std": 0.0}), np.random.default_rng(0))
            try:
                rgb, depth = cam.render_rgbd(data)
            finally:
                cam.close()
            frames.append((rgb.astype(int), depth))
    n = len(frames) // 2
    for (rgb0, d0), (rgb1, d1) in zip(frames[:n], frames[n:]):
        assert np.abs(rgb1 - rgb0).max() <= 2 and np.abs(rgb1 - rgb0).mean() < 0.2
        valid = (d0 > 0) & (d0 < 12.0)
        assert valid.mean() > 0.5 and np.abs(d1 - d0)[valid].max() < 1e-3
    for fine in (
        AppearanceConfig(texture_px_per_m=4.0, lighting=("night",), lighting_weights=None),
        AppearanceConfig(texture_px_per_m=4.0, ground=("garage",), ground_weights=None),
    ):
        _, appearance, spec = _build(app=fine, robot=False)
        assert appearance.lamps or appearance.reflectance > 0.0
        assert spec.geom("static/ground/0").size[2] == GROUND_GRID_FINE
