"""Scores against ground truth, as defined here and in docs/architecture.md (*Metrics*).

All functions take local-metre geometry (x east, y north [m]); ``score_files`` reads ``map.geojson``
and ``groundtruth.geojson`` (the shared schema, docs/architecture.md) and scores one against the
other, so scoring runs from the two files alone.

Markings (thresholds ``MARKING_OFFSET`` = 0.15 m, ``MARKING_ANGLE_DEG`` = 5°, ``MARKING_COVER`` = 80 %):
  a GT marking is *recovered* if the parts of mapped segments within 0.15 m of its centre line whose
  direction is within 5° of its own cover ≥ 80 % of its length (coverage = union of those parts'
  projections onto the GT centre line). Recall = recovered GT length / GT length. Precision = mapped
  length lying within 0.15 m of some GT marking / mapped length. Endpoint error = distance from each
  endpoint of a *matched* mapped segment (one that contributes coverage to some GT marking) to the
  nearest GT endpoint; median and p95. Colour accuracy (``score_files``) = the share of the mapped
  paint on a GT marking (length-weighted, each piece on the marking it overlaps most) mapped in that
  marking's colour.
Spots: one-to-one greedy matching of detected to GT polygons, highest IoU first, IoU ≥ 0.5. Overall the
  matching ignores type; per type it matches GT and detections of that type only. P, R, F1 with TP/FN/FP.
Occupancy: on the spots matched overall, occupied = positive: TP/TN/FP/FN, precision, recall,
  accuracy, overall and per GT type.
Vehicles: one-to-one greedy matching of mapped to GT footprints, highest IoU first, IoU ≥ 0.3
  (``VEHICLE_MIN_IOU``); P, R, F1 with TP/FN/FP (a kerb, wall or pole mapped as a vehicle is a false
  positive like any box on no car); on the matches, centre error [m] and heading error [rad] (of the
  footprints' long axes, modulo π), median and p95.
Localisation: ATE RMSE of (x, y) (no alignment: both trajectories are in ``map``), heading RMSE, final
  drift. Control: speed tracking RMSE, path cross-track RMSE.

A ratio whose denominator is zero is ``None`` (JSON null).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mapping.patrols import match_spots
from sim.eval.trajectory import resample

MARKING_OFFSET = 0.15  # [m]
MARKING_ANGLE_DEG = 5.0  # [deg]
MARKING_COVER = 0.8
SPOT_MIN_IOU = 0.5
VEHICLE_MIN_IOU = 0.3
SPOT_TYPES = ("perpendicular", "angled", "parallel", "cluster2x2")


def _ratio(num: float, den: float) -> float | None:
    return float(num) / float(den) if den > 0 else None


# ------------------------------------------------------------------------------------------ markings
def _segments(polylines: Sequence) -> np.ndarray:
    """(M,2,2) straight pieces of polylines [m] (zero-length pieces dropped)."""
    segs = []
    for pl in polylines:
        pl = np.asarray(pl, dtype=float).reshape(-1, 2)
        for a, b in itertools.pairwise(pl):
            if np.hypot(*(b - a)) > 1e-9:
                segs.append((a, b))
    return np.array(segs, dtype=float).reshape(-1, 2, 2)


def _clip(lo: np.ndarray, hi: np.ndarray, c: np.ndarray, k: np.ndarray, r0: float, r1: float):
    """Intersect parameter intervals [lo, hi] with {s : r0 <= c + k s <= r1} (vectorised)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        s0 = (r0 - c) / k
        s1 = (r1 - c) / k
    flat = np.abs(k) < 1e-12
    a = np.where(flat, np.where((c >= r0) & (c <= r1), -np.inf, np.inf), np.minimum(s0, s1))
    b = np.where(flat, np.where((c >= r0) & (c <= r1), np.inf, -np.inf), np.maximum(s0, s1))
    return np.maximum(lo, a), np.minimum(hi, b)


def _strip_interval(p, q, a, b, r):
    """Parameters s in [0,1] of p + s (q - p) whose distance to the infinite line ab is <= r and whose
    projection falls within segment ab. p, q: (2,); a, b: (G,2). Returns (lo, hi) arrays (G,)."""
    v = q - p
    ab = b - a
    lg = np.linalg.norm(ab, axis=1)
    u = ab / lg[:, None]
    n = np.column_stack((-u[:, 1], u[:, 0]))
    lo, hi = np.zeros(len(a)), np.ones(len(a))
    lo, hi = _clip(lo, hi, np.sum((p - a) * n, axis=1), n @ v, -r, r)
    lo, hi = _clip(lo, hi, np.sum((p - a) * u, axis=1), u @ v, 0.0, lg)
    return lo, hi


def _disc_interval(p, q, c, r):
    """Parameters s in [0,1] of p + s (q - p) within distance r of points c (G,2)."""
    v = q - p
    vv = float(v @ v)
    w = p - c
    bq = w @ v
    disc = bq**2 - vv * (np.sum(w * w, axis=1) - r * r)
    ok = disc >= 0
    sq = np.sqrt(np.where(ok, disc, 0.0))
    lo = np.where(ok, np.maximum((-bq - sq) / vv, 0.0), np.inf)
    hi = np.where(ok, np.minimum((-bq + sq) / vv, 1.0), -np.inf)
    return lo, hi


def _union_length(lo: np.ndarray, hi: np.ndarray) -> float:
    keep = hi > lo
    if not np.any(keep):
        return 0.0
    order = np.argsort(lo[keep])
    lo, hi = lo[keep][order], hi[keep][order]
    total, cur_lo, cur_hi = 0.0, lo[0], hi[0]
    for a, b in zip(lo[1:], hi[1:]):
        if a > cur_hi:
            total += cur_hi - cur_lo
            cur_lo, cur_hi = a, b
        else:
            cur_hi = max(cur_hi, b)
    return float(total + cur_hi - cur_lo)


def marking_metrics(
    gt: Sequence,
    mapped: Sequence,
    offset: float = MARKING_OFFSET,
    angle_deg: float = MARKING_ANGLE_DEG,
    cover: float = MARKING_COVER,
) -> dict:
    """Marking scores. ``gt``, ``mapped``: polylines ((K,2) arrays [m]) along the paint centre."""
    G, M = _segments(gt), _segments(mapped)
    g_len = np.linalg.norm(G[:, 1] - G[:, 0], axis=1) if len(G) else np.zeros(0)
    m_len = np.linalg.norm(M[:, 1] - M[:, 0], axis=1) if len(M) else np.zeros(0)
    cos_gate = np.cos(np.radians(angle_deg))
    cover_lo: list[list[float]] = [[] for _ in range(len(G))]
    cover_hi: list[list[float]] = [[] for _ in range(len(G))]
    matched = np.zeros(len(M), dtype=bool)
    near_len = 0.0
    if len(G):
        gu = (G[:, 1] - G[:, 0]) / g_len[:, None]
    for k in range(len(M)):
        p, q = M[k]
        if not len(G):
            break
        # precision: the part within `offset` of some GT segment (capsule = strip ∪ two discs)
        lo_s, hi_s = _strip_interval(p, q, G[:, 0], G[:, 1], offset)
        lo_a, hi_a = _disc_interval(p, q, G[:, 0], offset)
        lo_b, hi_b = _disc_interval(p, q, G[:, 1], offset)
        lo = np.minimum(np.minimum(np.where(hi_s > lo_s, lo_s, np.inf), lo_a), lo_b)
        hi = np.maximum(np.maximum(np.where(hi_s > lo_s, hi_s, -np.inf), hi_a), hi_b)
        near_len += _union_length(lo, hi) * m_len[k]
        # recall: coverage of GT markings by direction-compatible parts
        mu = (q - p) / m_len[k]
        ok = np.abs(gu @ mu) >= cos_gate
        for g in np.nonzero(ok & (hi_s > lo_s))[0]:
            a = G[g, 0]
            t0 = float((p + lo_s[g] * (q - p) - a) @ gu[g])
            t1 = float((p + hi_s[g] * (q - p) - a) @ gu[g])
            if abs(t1 - t0) > 1e-9:
                cover_lo[g].append(min(t0, t1))
                cover_hi[g].append(max(t0, t1))
                matched[k] = True
    covered = np.array(
        [
            _union_length(np.array(cover_lo[g]), np.array(cover_hi[g])) if cover_lo[g] else 0.0
            for g in range(len(G))
        ]
    )
    recovered = covered >= cover * g_len - 1e-9 if len(G) else np.zeros(0, bool)
    gt_ends = G.reshape(-1, 2)
    ends = M[matched].reshape(-1, 2)
    if len(ends) and len(gt_ends):
        err = np.min(np.linalg.norm(ends[:, None, :] - gt_ends[None, :, :], axis=2), axis=1)
        med, p95 = float(np.median(err)), float(np.percentile(err, 95))
    else:
        med = p95 = None
    return {
        "recall": _ratio(float(g_len[recovered].sum()), float(g_len.sum())),
        "precision": _ratio(near_len, float(m_len.sum())),
        "gt_length_m": float(g_len.sum()),
        "recovered_length_m": float(g_len[recovered].sum()),
        "mapped_length_m": float(m_len.sum()),
        "mapped_length_near_gt_m": float(near_len),
        "n_gt": int(len(G)),
        "n_recovered": int(recovered.sum()),
        "n_mapped": int(len(M)),
        "n_matched_mapped": int(matched.sum()),
        "endpoint_error_median_m": med,
        "endpoint_error_p95_m": p95,
        "n_endpoints": int(len(ends)),
    }


def marking_colour_accuracy(
    gt: Sequence, gt_colours: Sequence[str], mapped: Sequence, mapped_colours: Sequence[str]
) -> float | None:
    """Length-weighted share of the mapped paint lying on a GT marking (within ``MARKING_OFFSET`` and
    ``MARKING_ANGLE_DEG`` of it: the marking it overlaps most) that has that marking's colour."""
    cos_gate = np.cos(np.radians(MARKING_ANGLE_DEG))
    G = [np.asarray(g, float).reshape(-1, 2)[[0, -1]] for g in gt]
    if not G:
        return None
    a, b = np.array([g[0] for g in G]), np.array([g[1] for g in G])
    gu = (b - a) / np.maximum(np.linalg.norm(b - a, axis=1), 1e-12)[:, None]
    right = total = 0.0
    for m, colour in zip(mapped, mapped_colours):
        p, q = np.asarray(m, float).reshape(-1, 2)[[0, -1]]
        length = float(np.linalg.norm(q - p))
        if length <= 1e-9:
            continue
        lo, hi = _strip_interval(p, q, a, b, MARKING_OFFSET)
        on = np.where((np.abs(gu @ ((q - p) / length)) >= cos_gate) & (hi > lo), (hi - lo) * length, 0.0)
        if on.max() <= 0.0:
            continue
        k = int(np.argmax(on))
        total += on[k]
        right += on[k] * (str(colour) == str(gt_colours[k]))
    return _ratio(right, total)


# ------------------------------------------------------------------------------------------- spots
@dataclass(frozen=True, eq=False)
class ScoredSpot:
    """A spot for scoring: polygon (K,2) [m], type, occupied (None when unknown)."""

    polygon: np.ndarray
    type: str
    occupied: bool | None = None


def _prf(tp: int, fp: int, fn: int) -> dict:
    return {
        "tp": tp,
        "fp": fp,
        "fn": fn,
        "precision": _ratio(tp, tp + fp),
        "recall": _ratio(tp, tp + fn),
        "f1": _ratio(2 * tp, 2 * tp + fp + fn),
    }


def spot_metrics(gt: Sequence[ScoredSpot], det: Sequence[ScoredSpot], min_iou: float = SPOT_MIN_IOU) -> dict:
    """Spot scores: overall (type-agnostic matching) and per type (matching within the type)."""
    matches = match_spots([s.polygon for s in gt], [s.polygon for s in det], min_iou)
    out = {
        "overall": _prf(len(matches), len(det) - len(matches), len(gt) - len(matches)),
        "per_type": {},
        "mean_iou": float(np.mean([m[2] for m in matches])) if matches else None,
    }
    for t in SPOT_TYPES:
        gi = [s for s in gt if s.type == t]
        di = [s for s in det if s.type == t]
        m = match_spots([s.polygon for s in gi], [s.polygon for s in di], min_iou)
        out["per_type"][t] = _prf(len(m), len(di) - len(m), len(gi) - len(m))
    return out


def _confusion(pairs: Sequence[tuple[bool, bool]]) -> dict:
    tp = sum(1 for g, d in pairs if g and d)
    tn = sum(1 for g, d in pairs if not g and not d)
    fp = sum(1 for g, d in pairs if not g and d)
    fn = sum(1 for g, d in pairs if g and not d)
    return {
        "tp": tp,
        "tn": tn,
        "fp": fp,
        "fn": fn,
        "n": tp + tn + fp + fn,
        "precision": _ratio(tp, tp + fp),
        "recall": _ratio(tp, tp + fn),
        "accuracy": _ratio(tp + tn, tp + tn + fp + fn),
    }


def occupancy_metrics(
    gt: Sequence[ScoredSpot], det: Sequence[ScoredSpot], min_iou: float = SPOT_MIN_IOU
) -> dict:
    """Occupancy scores on the spots matched overall (occupied = positive), overall and per GT type.
    Matched pairs where either side has no occupancy are left out."""
    matches = match_spots([s.polygon for s in gt], [s.polygon for s in det], min_iou)
    pairs = [
        (gt[i], det[j]) for i, j, _ in matches if gt[i].occupied is not None and det[j].occupied is not None
    ]
    out = {"overall": _confusion([(bool(g.occupied), bool(d.occupied)) for g, d in pairs]), "per_type": {}}
    for t in SPOT_TYPES:
        out["per_type"][t] = _confusion(
            [(bool(g.occupied), bool(d.occupied)) for g, d in pairs if g.type == t]
        )
    return out


# ------------------------------------------------------------------------------------------ vehicles
def _long_axis(poly: np.ndarray) -> float:
    """Direction [rad] in [0, π) of a footprint's longer side (the first two edges of its ring)."""
    p = np.asarray(poly, float).reshape(-1, 2)
    e0, e1 = p[1] - p[0], p[2] - p[1]
    e = e0 if np.hypot(*e0) >= np.hypot(*e1) else e1
    return float(np.arctan2(e[1], e[0]) % np.pi)


def _median_p95(x: Sequence[float]) -> tuple[float | None, float | None]:
    if not len(x):
        return None, None
    return float(np.median(x)), float(np.percentile(x, 95))


def vehicle_metrics(gt: Sequence, mapped: Sequence, min_iou: float = VEHICLE_MIN_IOU) -> dict:
    """Vehicle map scores. ``gt``, ``mapped``: footprint polygons ((4,2) arrays [m], rectangles)."""
    matches = match_spots(gt, mapped, min_iou)
    centre, heading = [], []
    for i, j, _ in matches:
        g, m = np.asarray(gt[i], float), np.asarray(mapped[j], float)
        centre.append(float(np.linalg.norm(g.mean(axis=0) - m.mean(axis=0))))
        d = abs(_long_axis(g) - _long_axis(m))
        heading.append(float(min(d, np.pi - d)))
    c_med, c_p95 = _median_p95(centre)
    h_med, h_p95 = _median_p95(heading)
    return {
        **_prf(len(matches), len(mapped) - len(matches), len(gt) - len(matches)),
        "mean_iou": float(np.mean([m[2] for m in matches])) if matches else None,
        "centre_error_median_m": c_med,
        "centre_error_p95_m": c_p95,
        "heading_error_median_rad": h_med,
        "heading_error_p95_rad": h_p95,
    }


# ------------------------------------------------------------------------------ localisation, control
def localisation_metrics(true_xyyaw, est_xyyaw, t_true=None, t_est=None) -> dict:
    """ATE RMSE (x, y) [m], heading RMSE [rad], final drift [m] of an estimated trajectory (N,3) against
    the true one. With times [s] the estimate is interpolated at the true times (yaw unwrapped)."""
    tr = np.asarray(true_xyyaw, float).reshape(-1, 3)
    es = np.asarray(est_xyyaw, float).reshape(-1, 3)
    if t_true is not None and t_est is not None:
        tt, te = np.asarray(t_true, float), np.asarray(t_est, float)
        tr = tr[(tt >= te[0]) & (tt <= te[-1])] if len(te) else tr[:0]
        _, es = resample(te, es, tt)
    if len(tr) != len(es):
        raise ValueError(f"trajectories have {len(tr)} and {len(es)} samples; pass times to align them")
    if not len(tr):
        return {"ate_rmse_m": None, "heading_rmse_rad": None, "final_drift_m": None, "n": 0}
    e = np.linalg.norm(es[:, :2] - tr[:, :2], axis=1)
    dyaw = np.angle(np.exp(1j * (es[:, 2] - tr[:, 2])))
    return {
        "ate_rmse_m": float(np.sqrt(np.mean(e**2))),
        "heading_rmse_rad": float(np.sqrt(np.mean(dyaw**2))),
        "final_drift_m": float(e[-1]),
        "n": int(len(e)),
    }


def _point_polyline_distance(pts: np.ndarray, path: np.ndarray, block: int = 2_000_000) -> np.ndarray:
    """Distance [m] of each of the (N,2) points to the (K,2) polyline, in chunks of about ``block``
    point-segment pairs (a whole patrol's 10⁵ poses against a 4,000-vertex route would need 7 GB at once)."""
    a, b = path[:-1], path[1:]
    ab = b - a
    L2 = np.maximum(np.sum(ab * ab, axis=1), 1e-18)
    out = np.empty(len(pts))
    step = max(1, block // max(len(a), 1))
    for i in range(0, len(pts), step):
        q = pts[i : i + step]
        t = np.clip(np.einsum("nkd,kd->nk", q[:, None, :] - a[None], ab) / L2, 0.0, 1.0)
        proj = a[None] + t[..., None] * ab[None]
        out[i : i + step] = np.min(np.linalg.norm(q[:, None, :] - proj, axis=2), axis=1)
    return out


def control_metrics(speed_ref=None, speed_meas=None, positions=None, path=None) -> dict:
    """Speed tracking RMSE [m/s] of measured against reference speeds (same samples) and path
    cross-track RMSE [m] of positions (N,2) against a reference polyline (K,2)."""
    out = {"speed_rmse_mps": None, "cross_track_rmse_m": None}
    if speed_ref is not None and speed_meas is not None:
        r, m = np.asarray(speed_ref, float), np.asarray(speed_meas, float)
        if r.shape != m.shape:
            raise ValueError(f"speed series differ in shape: {r.shape} vs {m.shape}")
        out["speed_rmse_mps"] = float(np.sqrt(np.mean((r - m) ** 2))) if r.size else None
    if positions is not None and path is not None:
        p = np.asarray(positions, float).reshape(-1, 2)
        pl = np.asarray(path, float).reshape(-1, 2)
        if len(pl) < 2:
            raise ValueError("the reference path needs at least two points")
        out["cross_track_rmse_m"] = (
            float(np.sqrt(np.mean(_point_polyline_distance(p, pl) ** 2))) if len(p) else None
        )
    return out


# --------------------------------------------------------------------------------------- from files
def score_geometry(
    map_markings: Sequence,
    gt_markings: Sequence,
    map_spots: Sequence[ScoredSpot],
    gt_spots: Sequence[ScoredSpot],
    map_vehicles: Sequence = (),
    gt_vehicles: Sequence = (),
) -> dict:
    """Markings, spots, occupancy and vehicle scores from local-metre geometry."""
    return {
        "markings": marking_metrics(gt_markings, map_markings),
        "spots": spot_metrics(gt_spots, map_spots),
        "occupancy": occupancy_metrics(gt_spots, map_spots),
        "vehicles": vehicle_metrics(gt_vehicles, map_vehicles),
    }


def _features_local(path: str | Path, proj_to=None):
    """Features of a GeoJSON file in local metres of ``proj_to`` (default: the file's own origin)."""
    from mapping.geojson import read_collection

    proj, feats = read_collection(Path(path))
    if proj_to is not None and (proj_to.lat0, proj_to.lon0) != (proj.lat0, proj.lon0):
        feats = [
            type(f)(f.kind, f.id, proj_to.to_local(proj.to_lonlat(f.geometry)), f.properties) for f in feats
        ]
    return proj, feats


def _scored_spots(feats) -> list[ScoredSpot]:
    return [
        ScoredSpot(
            f.geometry,
            str(f.properties["type"]),
            None if f.properties.get("occupied") is None else bool(f.properties["occupied"]),
        )
        for f in feats
        if f.kind == "spot"
    ]


def score_files(map_geojson: str | Path, groundtruth_geojson: str | Path) -> dict:
    """Markings, spots, occupancy and vehicle scores of ``map.geojson`` against ``groundtruth.geojson``,
    from the two files alone (the map is brought into the ground truth's local frame through WGS84
    when the origins differ)."""
    gt_proj, gt = _features_local(groundtruth_geojson)
    _, mp = _features_local(map_geojson, gt_proj)
    out = score_geometry(
        [f.geometry for f in mp if f.kind == "marking"],
        [f.geometry for f in gt if f.kind == "marking"],
        _scored_spots(mp),
        _scored_spots(gt),
        [f.geometry for f in mp if f.kind == "vehicle"],
        [f.geometry for f in gt if f.kind == "vehicle"],
    )
    marks = [f for f in mp if f.kind == "marking"]
    gt_marks = [f for f in gt if f.kind == "marking"]
    out["markings"]["colour_accuracy"] = marking_colour_accuracy(
        [f.geometry for f in gt_marks],
        [f.properties.get("color") for f in gt_marks],
        [f.geometry for f in marks],
        [f.properties.get("color") for f in marks],
    )
    out["counts"] = {
        "map": {k: sum(f.kind == k for f in mp) for k in ("marking", "spot", "vehicle", "path")},
        "groundtruth": {k: sum(f.kind == k for f in gt) for k in ("marking", "spot", "vehicle", "path")},
    }
    return out


# ------------------------------------------------------------------------------------ segmentation
def confusion_matrix(pred: np.ndarray, gt: np.ndarray, n: int | None = None) -> np.ndarray:
    """n×n pixel confusion matrix (rows = ground truth, columns = prediction) of two label arrays of
    :class:`perception.types.SegClass` ids; accumulate matrices of several images by adding them."""
    from perception.types import SegClass

    n = len(SegClass) if n is None else n
    g, p = gt.ravel().astype(np.int64), pred.ravel().astype(np.int64)
    return np.bincount(g * n + p, minlength=n * n).reshape(n, n)


def class_iou(cm: np.ndarray) -> dict[str, float | None]:
    """Per-class IoU = TP / (TP + FP + FN) from a confusion matrix, keyed by lower-case
    :class:`perception.types.SegClass` name; ``None`` for a class absent from both prediction and truth."""
    from perception.types import SegClass

    tp = np.diag(cm).astype(float)
    union = cm.sum(0) + cm.sum(1) - tp
    return {c.name.lower(): (float(tp[c] / union[c]) if union[c] else None) for c in SegClass}
