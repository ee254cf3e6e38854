"""An independent scorer: recomputes the marking, spot and occupancy metrics from two GeoJSON files
with json + shapely + numpy only (its own lon/lat reading, shapely buffers instead of the analytic
intervals of sim.eval.metrics) and checks it agrees with ``sim.eval.metrics.score_files`` — on synthetic
files with answers worked out by hand and on randomly perturbed ones.

The independent part (``independent_score`` and helpers) imports nothing from sim/ or mapping/. The
files are written with the shared schema builders (mapping.geojson), as the run writes them.
"""

import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import LineString, Point, Polygon
from shapely.ops import unary_union

# ------------------------------------------------------------------ the independent scorer (no project code)
_A, _E2 = 6378137.0, 6.69437999014e-3  # WGS84


def _local(lonlat, lat0, lon0):
    """lon/lat [deg] -> local east/north [m] by the tangent-plane approximation at the origin (sub-mm
    agreement with the azimuthal equidistant projection over a parking lot)."""
    ll = np.asarray(lonlat, float).reshape(-1, 2)
    phi0 = math.radians(lat0)
    w = 1.0 - _E2 * math.sin(phi0) ** 2
    n_rad, m_rad = _A / math.sqrt(w), _A * (1.0 - _E2) / w**1.5
    x = np.radians(ll[:, 0] - lon0) * math.cos(phi0) * n_rad
    y = np.radians(ll[:, 1] - lat0) * m_rad
    return np.column_stack((x, y))


def _read(path, origin=None):
    fc = json.loads(Path(path).read_text())
    lat0, lon0 = (fc["origin"]["lat"], fc["origin"]["lon"]) if origin is None else origin
    marks, spots = [], []
    for f in fc["features"]:
        p, g = f["properties"], f["geometry"]
        if p["kind"] == "marking":
            xy = _local(g["coordinates"], lat0, lon0)
            marks += [LineString([a, b]) for a, b in itertools.pairwise(xy) if np.hypot(*(b - a)) > 1e-9]
        elif p["kind"] == "spot":
            spots.append((Polygon(_local(g["coordinates"][0], lat0, lon0)), p["type"], p.get("occupied")))
    return (fc["origin"]["lat"], fc["origin"]["lon"]), marks, spots


def _direction(ls):
    (x0, y0), (x1, y1) = ls.coords[0], ls.coords[-1]
    v = np.array([x1 - x0, y1 - y0])
    return v / np.linalg.norm(v)


def _intervals_length(iv):
    if not iv:
        return 0.0
    return (
        unary_union([LineString([(a, 0), (b, 0)]) for a, b in iv if b - a > 1e-12]).length
        if any(b - a > 1e-12 for a, b in iv)
        else 0.0
    )


def _markings(gt, mp):
    cos5 = math.cos(math.radians(5.0))
    strips = [g.buffer(0.15, cap_style="flat") for g in gt]
    near = unary_union([g.buffer(0.15, quad_segs=256) for g in gt]) if gt else None
    matched = [False] * len(mp)
    recovered_len = 0.0
    for g, strip in zip(gt, strips):
        iv = []
        for k, m in enumerate(mp):
            if abs(float(_direction(g) @ _direction(m))) < cos5:
                continue
            piece = m.intersection(strip)
            if piece.is_empty or piece.length <= 1e-9:
                continue
            ts = (
                [g.project(Point(c)) for c in piece.coords]
                if piece.geom_type == "LineString"
                else [g.project(Point(c)) for part in piece.geoms for c in part.coords]
            )
            iv.append((min(ts), max(ts)))
            matched[k] = True
        if _intervals_length(iv) >= 0.8 * g.length - 1e-9:
            recovered_len += g.length
    gt_len = sum(g.length for g in gt)
    mp_len = sum(m.length for m in mp)
    near_len = sum(m.intersection(near).length for m in mp) if near is not None else 0.0
    gt_ends = np.array([c for g in gt for c in (g.coords[0], g.coords[-1])])
    ends = np.array([c for m, ok in zip(mp, matched) if ok for c in (m.coords[0], m.coords[-1])])
    err = np.array([np.min(np.hypot(*(gt_ends - e).T)) for e in ends])
    return {
        "recall": recovered_len / gt_len if gt_len else None,
        "precision": near_len / mp_len if mp_len else None,
        "endpoint_error_median_m": float(np.median(err)) if len(err) else None,
        "endpoint_error_p95_m": float(np.percentile(err, 95)) if len(err) else None,
    }


def _greedy(gt, det):
    cands = []
    for i, (g, *_) in enumerate(gt):
        for j, (d, *_) in enumerate(det):
            inter = g.intersection(d).area
            iou = inter / (g.area + d.area - inter)
            if iou >= 0.5:
                cands.append((iou, i, j))
    cands.sort(key=lambda c: (-c[0], c[1], c[2]))
    ug, ud, out = set(), set(), []
    for _iou, i, j in cands:
        if i not in ug and j not in ud:
            ug.add(i)
            ud.add(j)
            out.append((i, j))
    return out


def _prf(tp, n_det, n_gt):
    fp, fn = n_det - tp, n_gt - tp
    return {
        "tp": tp,
        "fp": fp,
        "fn": fn,
        "precision": tp / (tp + fp) if tp + fp else None,
        "recall": tp / (tp + fn) if tp + fn else None,
        "f1": 2 * tp / (2 * tp + fp + fn) if tp + fp + fn else None,
    }


def _conf(pairs):
    tp = sum(g and d for g, d in pairs)
    tn = sum((not g) and (not d) for g, d in pairs)
    fp = sum((not g) and d for g, d in pairs)
    fn = sum(g and (not d) for g, d in pairs)
    n = tp + tn + fp + fn
    return {
        "tp": tp,
        "tn": tn,
        "fp": fp,
        "fn": fn,
        "n": n,
        "precision": tp / (tp + fp) if tp + fp else None,
        "recall": tp / (tp + fn) if tp + fn else None,
        "accuracy": (tp + tn) / n if n else None,
    }


TYPES = ("perpendicular", "angled", "parallel", "cluster2x2")


def independent_score(map_path, gt_path):
    origin, gt_marks, gt_spots = _read(gt_path)
    _, mp_marks, mp_spots = _read(map_path, origin)
    m = _greedy(gt_spots, mp_spots)
    spots = {"overall": _prf(len(m), len(mp_spots), len(gt_spots)), "per_type": {}}
    for t in TYPES:
        gi = [s for s in gt_spots if s[1] == t]
        di = [s for s in mp_spots if s[1] == t]
        spots["per_type"][t] = _prf(len(_greedy(gi, di)), len(di), len(gi))
    pairs = [(gt_spots[i], mp_spots[j]) for i, j in m]
    occ = {
        "overall": _conf([(bool(g[2]), bool(d[2])) for g, d in pairs]),
        "per_type": {t: _conf([(bool(g[2]), bool(d[2])) for g, d in pairs if g[1] == t]) for t in TYPES},
    }
    return {"markings": _markings(gt_marks, mp_marks), "spots": spots, "occupancy": occ}


# --------------------------------------------------------------------------------- synthetic files
def _write(tmp_path, name, marks, spots, origin):
    """Write geometry given in metres about ORIGIN into a file whose own origin is ``origin``."""
    from mapping.geo import LocalProjection
    from mapping.geojson import dumps, feature_collection, marking_feature, spot_feature

    proj, base = LocalProjection(*origin), LocalProjection(*ORIGIN)

    def tr(xy):
        return proj.to_local(base.to_lonlat(np.asarray(xy, float)))

    feats = [marking_feature(f"m{k}", *tr([a, b]), 0.12, "white", proj) for k, (a, b) in enumerate(marks)]
    feats += [
        spot_feature(f"s{k}", tr(poly), t, occ, proj, confidence=0.9)
        for k, (poly, t, occ) in enumerate(spots)
    ]
    path = tmp_path / name
    path.write_text(dumps(feature_collection(feats, proj)))
    return path


def _box(x0, y0, w=2.7, d=5.5):
    return np.array([[x0, y0], [x0 + w, y0], [x0 + w, y0 + d], [x0, y0 + d]])


def _lot():
    """GT: 6 perpendicular, 3 angled (parallelograms), 2 parallel spots; markings for them."""
    spots, marks = [], []
    for k in range(6):
        spots.append((_box(2.7 * k, 0.0), "perpendicular", k % 2 == 0))
        marks.append(((2.7 * k, 0.0), (2.7 * k, 5.5)))
    marks.append(((0.0, 5.5), (16.2, 5.5)))
    pitch, dx = 2.7 / math.sin(math.radians(60)), 6.0 * math.cos(math.radians(60))
    for k in range(3):
        x = 25.0 + k * pitch
        spots.append(
            (np.array([[x, 0], [x + pitch, 0], [x + pitch + dx, 5.2], [x + dx, 5.2]]), "angled", k == 1)
        )
    for k in range(2):
        spots.append((_box(6.7 * k, -12.0, 6.7, 2.5), "parallel", k == 0))
    return marks, spots


ORIGIN = (45.5017, -73.5673)


def test_independent_scorer_agrees_on_a_known_case(tmp_path):
    from sim.eval.metrics import score_files

    gt_marks, gt_spots = _lot()
    # the map: marking 0 exact, 1 offset 0.1 m (recovered), 2 offset 0.2 m (lost), 3 only 70 % long
    # (lost), the rest exact; one false line 5 m long far away
    mp_marks = [gt_marks[0], ((2.8, 0.0), (2.8, 5.5)), ((5.6, 0.0), (5.6, 5.5)), ((8.1, 0.0), (8.1, 3.85))]
    mp_marks += gt_marks[4:] + [((0.0, 30.0), (5.0, 30.0))]
    # spots: 0 shifted 0.5 m (IoU 2.2/3.2 = 0.6875), 1 missing, 2 typed angled (overall TP, per-type FN+FP),
    # 3 occupancy wrong, the rest exact; one false spot
    mp_spots = (
        [
            (gt_spots[0][0] + [0.5, 0.0], "perpendicular", True),
            (gt_spots[2][0], "angled", True),
            (gt_spots[3][0], "perpendicular", True),
        ]
        + gt_spots[4:]
        + [(_box(50, 50), "perpendicular", False)]
    )
    gt_path = _write(tmp_path, "gt.geojson", gt_marks, gt_spots, ORIGIN)
    map_path = _write(tmp_path, "map.geojson", mp_marks, mp_spots, (ORIGIN[0] + 1e-4, ORIGIN[1] - 1e-4))
    ours, theirs = score_files(map_path, gt_path), independent_score(map_path, gt_path)

    gt_len = 6 * 5.5 + 16.2
    lost = 5.5 + 5.5
    expect_recall = (gt_len - lost) / gt_len
    mp_len = 5.5 * 3 + 3.85 + 2 * 5.5 + 16.2 + 5.0
    for r in (ours, theirs):
        assert r["markings"]["recall"] == pytest.approx(expect_recall, abs=1e-6)
        o = r["spots"]["overall"]
        assert (o["tp"], o["fp"], o["fn"]) == (10, 1, 1)
        p = r["spots"]["per_type"]["perpendicular"]
        assert (p["tp"], p["fp"], p["fn"]) == (4, 1, 2)
        a = r["spots"]["per_type"]["angled"]
        assert (a["tp"], a["fp"], a["fn"]) == (3, 1, 0)
        oc = r["occupancy"]["overall"]
        assert (oc["tp"], oc["tn"], oc["fp"], oc["fn"]) == (5, 4, 1, 0)
    # near GT: all but the false line and the 0.2 m offset line, of which only the top 0.15 m (within
    # 0.15 m of the end line at y = 5.5) counts
    near_expected = mp_len - 5.0 - (5.5 - 0.15)
    assert ours["markings"]["mapped_length_near_gt_m"] == pytest.approx(near_expected, abs=2e-3)
    _agree(ours, theirs)


def _agree(ours, theirs):
    for key in ("recall", "precision", "endpoint_error_median_m", "endpoint_error_p95_m"):
        a, b = ours["markings"][key], theirs["markings"][key]
        assert (a is None) == (b is None)
        if a is not None:
            assert a == pytest.approx(b, abs=2e-3), key
    for part in ("spots", "occupancy"):
        assert ours[part]["overall"] == pytest.approx(theirs[part]["overall"])
        for t in TYPES:
            assert ours[part]["per_type"][t] == pytest.approx(theirs[part]["per_type"][t]), (part, t)


@pytest.mark.parametrize("seed", range(6))
def test_independent_scorer_agrees_on_perturbed_maps(tmp_path, seed):
    from sim.eval.metrics import score_files

    rng = np.random.default_rng(seed)
    gt_marks, gt_spots = _lot()
    mp_marks = []
    for a, b in gt_marks:
        a, b = np.asarray(a, float), np.asarray(b, float)
        if rng.random() < 0.15:
            continue
        for _ in range(int(rng.integers(1, 3))):  # fragments with noise, some off by a lot
            t0, t1 = np.sort(rng.uniform(-0.05, 1.05, 2))
            s = rng.choice([0.03, 0.1, 0.3])
            mp_marks.append((a + t0 * (b - a) + rng.normal(0, s, 2), a + t1 * (b - a) + rng.normal(0, s, 2)))
    mp_marks += [(tuple(p), tuple(p + rng.normal(0, 3, 2))) for p in rng.uniform(-10, 40, (3, 2))]
    mp_spots = []
    for poly, t, occ in gt_spots:
        if rng.random() < 0.1:
            continue
        shift = rng.normal(0, 0.6, 2)
        t2 = t if rng.random() < 0.85 else str(rng.choice(TYPES))
        mp_spots.append((poly + shift, t2, bool(occ) if rng.random() < 0.8 else not occ))
    mp_spots += [
        (_box(*rng.uniform(-20, 60, 2)), "perpendicular", bool(rng.random() < 0.5)) for _ in range(2)
    ]
    gt_path = _write(tmp_path, "gt.geojson", gt_marks, gt_spots, ORIGIN)
    map_path = _write(tmp_path, "map.geojson", mp_marks, mp_spots, ORIGIN)
    _agree(score_files(map_path, gt_path), independent_score(map_path, gt_path))
