"""sim.world.layout: a hand-made layout imports, compiles, steps; round trip; malformed layouts rejected."""

from __future__ import annotations

import copy
import json
import math

import mujoco
import numpy as np
import pytest

from mapping.geo import LocalProjection
from perception.geometry import box_corners
from robot.config import ConfigError
from sim.world.lot import LotConfig

ORIGIN = (43.4723, -80.5449)
PROJ = LocalProjection(*ORIGIN)
TH = math.radians(60.0)
PITCH = 2.7 / math.sin(TH)
DEPTH = 6.5 * math.sin(TH)
DX = 6.5 * math.cos(TH)
X0 = 9.0
Y_A = DEPTH  # row A: entrance line (facing north), back at y = 0
Y_B = DEPTH + 6.5  # row B: entrance line (facing south), back at Y_B + DEPTH
Y_C = Y_B + DEPTH + 6.5  # row C: parallel stalls' entrance line, curb behind at Y_C + 2.5
LENGTH = 37.5
TOP = Y_C + 2.5


def _ll(xy):
    return [[float(lon), float(lat)] for lon, lat in PROJ.to_lonlat(np.asarray(xy, float))]


def _feat(kind, fid, gtype, xy, **props):
    if gtype == "Polygon":
        ring = _ll(xy)
        coords = [ring + [ring[0]]]
    elif gtype == "Point":
        coords = _ll([xy])[0]
    else:
        coords = _ll(xy)
    return {
        "type": "Feature",
        "id": fid,
        "geometry": {"type": gtype, "coordinates": coords},
        "properties": {"kind": kind, "id": fid, **props},
    }


def hand_layout() -> dict:
    """Two rows of 60° angled stalls facing each other across an aisle, a row of parallel stalls along the
    north curb, a lamp-post island at the west end of row B; curbs round a 37.5 m lot; one surveyed
    vehicle."""
    f = []
    occ = {"A01": True, "A02": False, "C02": True, "C03": False}
    for row, ye, sgn in (("A", Y_A, -1.0), ("B", Y_B, 1.0)):
        for k in range(6):
            xa = X0 + k * PITCH
            f.append(
                _feat(
                    "marking",
                    f"{row}-sep{k:02d}",
                    "LineString",
                    [[xa, ye], [xa + DX, ye + sgn * DEPTH]],
                    width_m=0.12,
                    color="white",
                )
            )
        yb = ye + sgn * DEPTH
        f.append(
            _feat(
                "marking",
                f"{row}-back",
                "LineString",
                [[X0 + DX, yb], [X0 + 5 * PITCH + DX, yb]],
                width_m=0.12,
                color="yellow" if row == "B" else "white",
            )
        )
        for k in range(5):
            xa = X0 + k * PITCH
            e = [[xa, ye], [xa + PITCH, ye]]
            poly = [e[0], e[1], [e[1][0] + DX, ye + sgn * DEPTH], [e[0][0] + DX, ye + sgn * DEPTH]]
            sid = f"{row}{k + 1:02d}"
            props = {"type": "angled"}
            if sid in occ:
                props["occupied"] = occ[sid]
            f.append(_feat("spot", sid, "Polygon", poly if sgn > 0 else poly[::-1], **props))
    for k in range(4):
        x = X0 + k * 6.7
        f.append(
            _feat("marking", f"C-sep{k:02d}", "LineString", [[x, Y_C], [x, TOP]], width_m=0.1, color="white")
        )
    for k in range(3):
        xa, xb = X0 + k * 6.7, X0 + (k + 1) * 6.7
        props = {"type": "parallel"}
        sid = f"C{k + 1:02d}"
        if sid in occ:
            props["occupied"] = occ[sid]
        f.append(_feat("spot", sid, "Polygon", [[xa, Y_C], [xb, Y_C], [xb, TOP], [xa, TOP]], **props))
    # a surveyed sedan nose-in in B03
    b3 = np.array([[X0 + 2 * PITCH, Y_B], [X0 + 3 * PITCH, Y_B]])
    centre = b3.mean(axis=0) + np.array([DX, DEPTH]) / 2
    f.append(_feat("vehicle", "survey-1", "Polygon", box_corners(centre, TH, 4.7, 1.82), height_m=1.5))
    # structure
    f.append(_feat("curb", "south", "LineString", [[-0.1, -0.1], [LENGTH + 0.1, -0.1]]))
    f.append(
        _feat(
            "curb",
            "north",
            "LineString",
            [[-0.1, TOP + 0.1], [LENGTH + 0.1, TOP + 0.1]],
            width_m=0.2,
            height_m=0.15,
        )
    )
    f.append(_feat("curb", "west", "LineString", [[-0.1, 0.0], [-0.1, TOP]]))
    f.append(_feat("curb", "east", "LineString", [[LENGTH + 0.1, 0.0], [LENGTH + 0.1, TOP]]))
    isl = [[6.6, Y_B], [7.8, Y_B], [7.8, Y_B + DEPTH], [6.6, Y_B + DEPTH]]
    f.append(_feat("island", "west-B", "Polygon", isl))
    f.append(_feat("pole", "lamp-1", "Point", [7.2, Y_B + DEPTH / 2], height_m=6.0))
    f.append(
        _feat(
            "building",
            "office",
            "Polygon",
            [[5.0, TOP + 4.0], [25.0, TOP + 4.0], [25.0, TOP + 12.0], [5.0, TOP + 12.0]],
            height_m=7.0,
        )
    )
    f.append(_feat("lot", "paved", "Polygon", [[0, 0], [LENGTH, 0], [LENGTH, TOP], [0, TOP]]))
    return {"type": "FeatureCollection", "origin": {"lat": ORIGIN[0], "lon": ORIGIN[1]}, "features": f}


def _write(tmp_path, fc, name="layout.geojson"):
    path = tmp_path / name
    path.write_text(json.dumps(fc))
    return path


def _scenario(tmp_path, fc, seed=0, extra=""):
    """A scenario TOML beside the layout, naming it relatively (resolved against the TOML's folder)."""
    from sim.scenario import load_scenario

    _write(tmp_path, fc)
    toml = tmp_path / "lot.toml"
    toml.write_text(
        f'name = "imported"\nseed = {seed}\nlayout_file = "layout.geojson"\n{extra}'
        "[appearance]\nasphalt_texture = false\n"
    )
    return load_scenario(toml)


def _build(sc):
    from sim.world.build import build_world

    return build_world(sc)  # the function `spr run` calls


def _by_id(fc, kind):
    from sim.world.layout import read_layout

    return {it.id: it for it in read_layout(fc).of(kind)}


def _same_ring(a, b, tol):
    """Two rings equal up to the starting corner and orientation, within ``tol`` [m]."""
    a, b = np.asarray(a), np.asarray(b)
    if len(a) != len(b):
        return False
    for ring in (b, b[::-1]):
        for k in range(len(b)):
            if np.max(np.linalg.norm(np.roll(ring, k, axis=0) - a, axis=1)) <= tol:
                return True
    return False


def test_hand_layout_imports_compiles_steps_and_ground_truth_matches(tmp_path):
    from mapping import geojson
    from sim.world.groundtruth import groundtruth_collection, layout_collection

    layout = hand_layout()
    sc = _scenario(tmp_path, layout, extra="[origin]\nlat = 10.0\nlon = 10.0\n")
    assert (sc.origin.lat, sc.origin.lon) == ORIGIN  # the layout's origin is the map origin
    lot, _, spec = _build(sc)
    model = spec.compile()
    data = mujoco.MjData(model)
    for _ in range(int(round(0.5 / model.opt.timestep))):
        mujoco.mj_step(model, data)
    assert np.all(np.isfinite(data.qpos)) and data.time == pytest.approx(0.5)
    geoms = {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, i) for i in range(model.ngeom)}
    for name in (
        "static/island/west-B",
        "static/pole/lamp-1",
        "static/curb/north",
        "static/building/office",
        "marking/A-sep00",
        "marking/B-back",
    ):  # markings may be split by wear gaps: marking/<id>/<k>
        assert name in geoms or any(g and g.startswith(name + "/") for g in geoms), name
    assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "vehicle/survey-1") >= 0
    assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "spr/chassis") >= 0

    # ground truth (shared schema) is valid; the full layout export equals the input within 1 mm
    assert geojson.problems(groundtruth_collection(lot, PROJ)) == []
    out = layout_collection(lot, PROJ)
    for kind in ("marking", "spot", "curb", "island", "pole", "building"):
        want, got = _by_id(layout, kind), _by_id(out, kind)
        got = {k.removeprefix(f"{kind}-"): v for k, v in got.items()}
        assert set(got) == set(want), kind
        for fid, w in want.items():
            if kind in ("spot", "island", "building"):
                assert _same_ring(w.raw, got[fid].raw, 1e-3), (kind, fid)
            else:
                assert np.max(np.abs(w.raw - got[fid].raw)) <= 1e-3, (kind, fid)
    surveyed = _by_id(out, "vehicle")["survey-1"]
    assert np.max(np.linalg.norm(surveyed.raw - _by_id(layout, "vehicle")["survey-1"].raw, axis=1)) <= 1e-3
    occupied = {v.spot_id: v.id for v in lot.vehicles}
    assert occupied["B03"] == "survey-1" and "A01" in occupied and "C02" in occupied
    assert "A02" not in occupied and "C03" not in occupied
    # entrances found from the layout: the aisle side of each row
    ys = {s.id[0]: {round(float(y), 3) for y in s.entrance[:, 1]} for s in lot.spots}
    assert ys == {"A": {round(Y_A, 3)}, "B": {round(Y_B, 3)}, "C": {round(Y_C, 3)}}
    assert len({s.row for s in lot.spots}) == 3


def test_route_passes_every_entrance_and_keeps_off_structure(tmp_path):
    from shapely.geometry import LineString, Point, Polygon

    from sim.world.layout import lot_from_geojson

    params = LotConfig()
    lot = lot_from_geojson(hand_layout(), params, np.random.default_rng(4))
    route = LineString(lot.route)
    assert np.allclose(lot.route[0], lot.route[-1])
    assert np.max(np.linalg.norm(np.diff(lot.route, axis=0), axis=1)) <= params.route_spacing + 1e-3
    for s in lot.spots:
        assert route.distance(Point(s.entrance.mean(axis=0))) <= params.route_offset + 0.3, s.id
    for s in lot.statics:
        assert route.distance(Polygon(s.footprint)) >= params.route_clearance - 1e-3, (s.kind, s.id)
    for v in lot.vehicles:
        assert route.distance(Polygon(v.footprint())) >= params.route_clearance - 1e-3, v.id
    assert (lot.start.x, lot.start.y) == tuple(lot.route[0])


def test_route_from_the_file_is_used_and_checked():
    from sim.world.layout import lot_from_geojson

    loop = [[3.0, 8.0], [33.0, 8.0], [33.0, 21.0], [3.0, 21.0], [3.0, 8.0]]
    fc = hand_layout()
    fc["features"].append(_feat("route", "patrol", "LineString", loop))
    lot = lot_from_geojson(fc, LotConfig(occupancy=0.0), np.random.default_rng(0))
    assert np.allclose(lot.route[0], loop[0], atol=1e-3) and lot.start.yaw == pytest.approx(0.0, abs=1e-4)
    assert len(lot.route) > 100  # densified to route_spacing
    fc["features"][-1] = _feat(
        "route", "patrol", "LineString", [[3.0, 8.0], [33.0, 8.0], [33.0, 15.0], [3.0, 15.0]]
    )
    with pytest.raises(ConfigError, match=r"'patrol'.*crosses (island|pole)"):
        lot_from_geojson(fc, LotConfig(occupancy=0.0), np.random.default_rng(0))


def test_occupancy_settings_fill_spots_without_occupied():
    from sim.world.layout import lot_from_geojson

    explicit = {"A01", "B03", "C02"}
    empty = lot_from_geojson(hand_layout(), LotConfig(occupancy=0.0), np.random.default_rng(1))
    assert {v.spot_id for v in empty.vehicles} == explicit
    full = lot_from_geojson(hand_layout(), LotConfig(occupancy=1.0), np.random.default_rng(1))
    assert {v.spot_id for v in full.vehicles} == {s.id for s in full.spots} - {"A02", "C03"}
    for v in full.vehicles:  # parked inside the stall as the generator does (MAX_PROTRUSION aside)
        from shapely.geometry import Polygon

        spot = next(s for s in full.spots if s.id == v.spot_id)
        assert Polygon(v.footprint()).difference(Polygon(spot.polygon).buffer(0.6)).area < 1e-6, v.id


def test_round_trip_gives_byte_identical_mjcf():
    from sim.world.appearance import AppearanceConfig, resolve_appearance
    from sim.world.groundtruth import layout_collection
    from sim.world.layout import lot_from_geojson
    from sim.world.mjcf import world_spec

    def xml(src, seed):
        lot_rng, app_rng = np.random.default_rng(seed).spawn(2)
        lot = lot_from_geojson(src, LotConfig(), lot_rng)
        app = resolve_appearance(AppearanceConfig(asphalt_texture=False), lot, app_rng)
        return lot, world_spec(lot, app, None).to_xml()

    texts = []
    for seed in (0, 5):
        lot, first = xml(hand_layout(), seed)
        _, again = xml(json.loads(json.dumps(layout_collection(lot, PROJ))), seed)
        assert again == first
        texts.append(first)
    assert texts[0] != texts[1]


def _mutate(fc, fid, fn):
    fc = copy.deepcopy(fc)
    for f in fc["features"]:
        if f["properties"].get("id") == fid:
            fn(f)
            return fc
    raise KeyError(fid)


def _bowtie(f):
    ring = f["geometry"]["coordinates"][0]
    ring[1], ring[2] = ring[2], ring[1]


def _shift_east(f, dx=1.0):
    xy = PROJ.to_local(np.array(f["geometry"]["coordinates"][0]))
    f["geometry"]["coordinates"][0] = _ll(xy + [dx, 0.0])


def _far_north(f):
    f["geometry"]["coordinates"] = _ll([[X0, TOP + 3.0], [X0 + 1.0, TOP + 3.0]])


def _projected(f):
    f["geometry"]["coordinates"] = [[541234.5, 4813950.1], [541236.5, 4813950.1]]


def _no_id(fc):
    fc = copy.deepcopy(fc)
    f = fc["features"][3]
    del f["id"], f["properties"]["id"]
    f["properties"]["kind"] = "lamp"
    return fc


def _crooked(f):
    xy = PROJ.to_local(np.array(f["geometry"]["coordinates"][0][:-1]))
    xy[2] += [0.5, 0.0]
    ring = _ll(xy)
    f["geometry"]["coordinates"] = [ring + [ring[0]]]


def _remote(f):
    f["geometry"]["coordinates"] = [[c[0] + 0.5, c[1]] for c in f["geometry"]["coordinates"]]


MALFORMED = {
    "self-intersecting": (lambda fc: _mutate(fc, "A03", _bowtie), r"'A03'.*self-intersecting"),
    "overlap": (lambda fc: _mutate(fc, "B02", _shift_east), r"'B0[23]'.*overlaps spot 'B0[23]'"),
    "outside": (lambda fc: _mutate(fc, "C-sep00", _far_north), r"'C-sep00'.*outside the lot"),
    "not-wgs84": (lambda fc: _mutate(fc, "A-sep01", _projected), r"'A-sep01'.*not WGS84"),
    "no-origin": (lambda fc: {k: v for k, v in fc.items() if k != "origin"}, r"missing origin"),
    "unknown-kind": (
        lambda fc: _mutate(fc, "lamp-1", lambda f: f["properties"].update(kind="lamp")),
        r"'lamp-1'.*unknown kind 'lamp'",
    ),
    "unknown-kind-no-id": (_no_id, r"feature #3: unknown kind"),
    "crs": (
        lambda fc: {**fc, "crs": {"type": "name", "properties": {"name": "EPSG:32617"}}},
        r"crs 'EPSG:32617'",
    ),
    "not-rectangle": (lambda fc: _mutate(fc, "west-B", _crooked), r"'west-B'.*rectangle"),
    "far": (lambda fc: _mutate(fc, "north", _remote), r"'north'.*km from the origin"),
    "marking-props": (
        lambda fc: _mutate(fc, "A-back", lambda f: f["properties"].pop("width_m")),
        r"'A-back'.*width_m",
    ),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_layouts_are_rejected_naming_the_feature(case, tmp_path):
    from sim.world.layout import read_layout

    make, pattern = MALFORMED[case]
    path = _write(tmp_path, make(hand_layout()))
    with pytest.raises(ConfigError, match=pattern) as err:
        read_layout(path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_cli_with_a_bad_layout_exits_nonzero_with_one_line_and_writes_nothing(tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path

    bad = _write(tmp_path, MALFORMED["self-intersecting"][0](hand_layout()), "bad.geojson")
    out = tmp_path / "out"
    root = Path(__file__).resolve().parents[3]
    res = subprocess.run(
        [sys.executable, "-m", "sim.cli", "world", "--from-geojson", str(bad), "--out", str(out)],
        cwd=root,
        capture_output=True,
        text=True,
        env={**os.environ, "MUJOCO_GL": "egl"},
        timeout=120,
    )
    assert res.returncode != 0
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("spr: error:") and "'A03'" in lines[0], res.stderr
    assert not out.exists()


def test_clockwise_rings_are_accepted_and_reoriented():
    from sim.world.layout import read_layout

    def reverse(f):
        ring = f["geometry"]["coordinates"][0]
        f["geometry"]["coordinates"][0] = ring[::-1]

    fc = _mutate(_mutate(hand_layout(), "A03", reverse), "west-B", reverse)
    a, b = read_layout(hand_layout()), read_layout(fc)
    for kind in ("spot", "island"):
        for x, y in zip(a.of(kind), b.of(kind)):
            assert x.id == y.id and _same_ring(x.xy, y.xy, 1e-6)


def test_generated_lot_layout_round_trips_with_fences_and_trees():
    from sim.world.appearance import AppearanceConfig, resolve_appearance
    from sim.world.groundtruth import layout_collection
    from sim.world.layout import lot_from_geojson
    from sim.world.lot import generate_lot
    from sim.world.mjcf import world_spec

    params = LotConfig(layout="angled", rows=2, spots_per_row=4, trees=True, buildings=1)
    gen = generate_lot(params, np.random.default_rng(2))
    texts = []
    src = layout_collection(gen, PROJ)
    for _ in range(2):
        lot_rng, app_rng = np.random.default_rng(9).spawn(2)
        lot = lot_from_geojson(src, params, lot_rng)
        texts.append(
            world_spec(
                lot, resolve_appearance(AppearanceConfig(asphalt_texture=False), lot, app_rng)
            ).to_xml()
        )
        src = json.loads(json.dumps(layout_collection(lot, PROJ)))
    assert texts[0] == texts[1]
    kinds = {s.kind for s in lot.statics}
    assert {"curb", "island", "pole", "fence", "tree", "building"} <= kinds
    assert {v.spot_id for v in lot.vehicles} == {v.spot_id for v in gen.vehicles}
    for v in lot.vehicles:  # the file's vehicles are kept (within the 0.1 mm grid)
        g = next(w for w in gen.vehicles if w.id == v.id)
        assert np.max(np.abs(v.footprint() - g.footprint())) < 1e-3
