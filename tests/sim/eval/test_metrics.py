"""The metrics of docs/architecture.md on hand-made cases whose answers are worked out by hand."""

import numpy as np
import pytest

from sim.eval.metrics import (
    ScoredSpot,
    control_metrics,
    localisation_metrics,
    marking_colour_accuracy,
    marking_metrics,
    match_spots,
    occupancy_metrics,
    spot_metrics,
    vehicle_metrics,
)

GT = [np.array([[0.0, 0.0], [10.0, 0.0]])]


def _m(*pts):
    return np.array(pts, dtype=float)


def test_recovered_marking_recall_precision_and_endpoint_error():
    r = marking_metrics(GT, [_m((0.5, 0.05), (9.5, 0.05))])
    assert r["recall"] == pytest.approx(1.0) and r["precision"] == pytest.approx(1.0)
    assert r["n_recovered"] == 1 and r["n_endpoints"] == 2
    assert r["endpoint_error_median_m"] == pytest.approx(np.hypot(0.5, 0.05))
    assert r["endpoint_error_p95_m"] == pytest.approx(np.hypot(0.5, 0.05))


def test_cover_threshold_is_80_percent_of_length_and_fragments_union():
    assert marking_metrics(GT, [_m((0, 0), (8.0, 0))])["recall"] == pytest.approx(1.0)
    assert marking_metrics(GT, [_m((0, 0), (7.9, 0))])["recall"] == pytest.approx(0.0)
    # two overlapping fragments: union 8.5 m covers, each alone does not; overlap not double counted
    r = marking_metrics(GT, [_m((0, 0), (5, 0)), _m((4, 0), (8.5, 0))])
    assert r["recall"] == pytest.approx(1.0)
    assert marking_metrics(GT, [_m((0, 0), (5, 0)), _m((1, 0), (5, 0))])["recall"] == 0.0


def test_offset_and_angle_gates():
    far = marking_metrics(GT, [_m((0, 0.2), (10, 0.2))])
    assert far["recall"] == 0.0 and far["precision"] == 0.0 and far["n_endpoints"] == 0
    assert far["endpoint_error_median_m"] is None
    near = marking_metrics(GT, [_m((0, 0.14), (10, 0.14))])
    assert near["recall"] == 1.0 and near["precision"] == pytest.approx(1.0)
    # a line through (5, 0) at 6 degrees: direction fails the 5 degree gate (no recall), but the part
    # within 0.15 m of the GT counts for precision: 2 * 0.15 / sin(6 deg)
    th = np.radians(6.0)
    c, s = np.cos(th), np.sin(th)
    r = marking_metrics(GT, [_m((5 - 4 * c, -4 * s), (5 + 4 * c, 4 * s))])
    assert r["recall"] == 0.0
    assert r["mapped_length_near_gt_m"] == pytest.approx(2 * 0.15 / s, rel=1e-9)
    th = np.radians(4.0)
    c, s = np.cos(th), np.sin(th)
    r = marking_metrics([_m((0, 0), (2, 0))], [_m((1 - c, -s), (1 + c, s))])
    assert r["n_matched_mapped"] == 1  # within 5 degrees: coverage 2*0.15/tan(4 deg) > 2 m
    assert r["recall"] == 1.0


def test_recall_is_length_weighted_and_precision_counts_end_caps():
    gt = GT + [_m((0, 5), (5, 5))]
    r = marking_metrics(gt, [_m((-2, 0), (10, 0))])
    assert r["recall"] == pytest.approx(10 / 15)
    assert r["precision"] == pytest.approx(10.15 / 12)  # 0.15 m cap before (0, 0) is "within 0.15 m"
    assert r["endpoint_error_median_m"] == pytest.approx(1.0)  # errors 2 and 0
    r = marking_metrics(gt, [_m((0, 0), (5, 0), (10, 0))])  # a polyline counts piece by piece
    assert r["n_mapped"] == 2 and r["recall"] == pytest.approx(10 / 15)
    empty = marking_metrics(gt, [])
    assert empty["recall"] == 0.0 and empty["precision"] is None


def _box(x0, x1, y0=0.0, y1=1.0):
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])


def test_spot_matching_is_greedy_highest_iou_first():
    g = [_box(0, 1), _box(0.2, 1.2)]
    d = [_box(0.15, 1.15)]
    # IoU(g0, d) = 0.85/1.15, IoU(g1, d) = 0.95/1.05: the higher one wins even though g0 comes first
    assert match_spots(g, d) == [(1, 0, pytest.approx(0.95 / 1.05))]
    # IoU exactly 0.5 matches, below does not
    assert len(match_spots([_box(0, 1)], [_box(0, 0.5)])) == 1
    assert match_spots([_box(0, 1)], [_box(0, 0.49)]) == []


def test_spot_prf_overall_and_per_type():
    gt = [
        ScoredSpot(_box(0, 1), "perpendicular"),
        ScoredSpot(_box(2, 3), "perpendicular"),
        ScoredSpot(_box(4, 5), "angled"),
        ScoredSpot(_box(6, 7), "parallel"),
    ]
    det = [
        ScoredSpot(_box(0.05, 1.05), "perpendicular"),
        ScoredSpot(_box(4.1, 5.1), "perpendicular"),
        ScoredSpot(_box(6, 7), "parallel"),
        ScoredSpot(_box(20, 21), "cluster2x2"),
    ]
    r = spot_metrics(gt, det)
    o = r["overall"]
    assert (o["tp"], o["fp"], o["fn"]) == (3, 1, 1)
    assert (
        o["precision"] == pytest.approx(0.75)
        and o["recall"] == pytest.approx(0.75)
        and o["f1"] == pytest.approx(0.75)
    )
    p = r["per_type"]
    assert (p["perpendicular"]["tp"], p["perpendicular"]["fp"], p["perpendicular"]["fn"]) == (1, 1, 1)
    assert (p["angled"]["tp"], p["angled"]["fp"], p["angled"]["fn"]) == (0, 0, 1)
    assert p["angled"]["precision"] is None and p["angled"]["recall"] == 0.0 and p["angled"]["f1"] == 0.0
    assert (p["parallel"]["tp"], p["parallel"]["fp"], p["parallel"]["fn"]) == (1, 0, 0)
    assert (p["cluster2x2"]["tp"], p["cluster2x2"]["fp"], p["cluster2x2"]["fn"]) == (0, 1, 0)


def test_occupancy_confusion_on_matched_spots():
    gt_occ = [True, True, False, False, True, False]
    det_occ = [True, False, False, True, True, False]
    types = ["perpendicular", "perpendicular", "perpendicular", "angled", "angled", "parallel"]
    gt = [ScoredSpot(_box(2 * k, 2 * k + 1), t, o) for k, (t, o) in enumerate(zip(types, gt_occ))]
    det = [ScoredSpot(_box(2 * k, 2 * k + 1), t, o) for k, (t, o) in enumerate(zip(types, det_occ))]
    det.append(ScoredSpot(_box(50, 51), "angled", True))  # unmatched: not scored for occupancy
    r = occupancy_metrics(gt, det)["overall"]
    assert (r["tp"], r["tn"], r["fp"], r["fn"], r["n"]) == (2, 2, 1, 1, 6)
    assert r["precision"] == pytest.approx(2 / 3) and r["recall"] == pytest.approx(2 / 3)
    assert r["accuracy"] == pytest.approx(4 / 6)
    per = occupancy_metrics(gt, det)["per_type"]
    assert (per["perpendicular"]["tp"], per["perpendicular"]["tn"], per["perpendicular"]["fn"]) == (1, 1, 1)
    assert (per["angled"]["fp"], per["angled"]["tp"]) == (1, 1)
    assert (
        per["parallel"]["accuracy"] == 1.0
        and per["cluster2x2"]["n"] == 0
        and per["cluster2x2"]["accuracy"] is None
    )


def test_localisation_ate_heading_and_drift():
    t = np.linspace(0, 10, 101)
    true = np.column_stack((t, np.sin(t), np.full_like(t, np.pi - 0.05)))
    est = true + [0.3, 0.4, 0.0]
    est[:, 2] = -np.pi + 0.05  # 0.1 rad away across the wrap
    r = localisation_metrics(true, est)
    assert r["ate_rmse_m"] == pytest.approx(0.5) and r["final_drift_m"] == pytest.approx(0.5)
    assert r["heading_rmse_rad"] == pytest.approx(0.1)
    # growing drift e(t) = 0.1 t: RMSE = 0.1 sqrt(mean t^2), final 1.0; estimate sampled at other times
    te = np.linspace(0, 10, 37)
    est2 = np.column_stack((te + 0.1 * te, np.sin(te), np.zeros_like(te)))
    true2 = np.column_stack((t, np.sin(t), np.zeros_like(t)))
    r2 = localisation_metrics(true2, est2, t_true=t, t_est=te)
    assert r2["final_drift_m"] == pytest.approx(1.0)
    assert r2["ate_rmse_m"] == pytest.approx(0.1 * np.sqrt(np.mean(t**2)), rel=1e-2)
    with pytest.raises(ValueError):
        localisation_metrics(true, est[:50])


def test_control_speed_and_cross_track():
    r = control_metrics(
        [1.0, 1.0, 2.0, 2.0],
        [1.1, 0.9, 2.1, 1.9],
        positions=[(0, 0.2), (5, -0.2), (12, 0.0)],
        path=[(0, 0), (10, 0)],
    )
    assert r["speed_rmse_mps"] == pytest.approx(0.1)
    # the last point is 2 m past the path's end: distance 2
    assert r["cross_track_rmse_m"] == pytest.approx(np.sqrt((0.04 + 0.04 + 4.0) / 3))
    assert control_metrics() == {"speed_rmse_mps": None, "cross_track_rmse_m": None}


def test_cross_track_in_chunks_equals_all_at_once():
    """A whole patrol's poses are scored in blocks (memory); the distances do not depend on the block."""
    from sim.eval.metrics import _point_polyline_distance

    rng = np.random.default_rng(3)
    pts = rng.uniform(0.0, 40.0, (2500, 2))
    path = np.cumsum(rng.normal(0.0, 1.0, (300, 2)), axis=0)
    whole = _point_polyline_distance(pts, path, block=10**12)
    assert np.array_equal(_point_polyline_distance(pts, path, block=1000), whole)
    assert np.array_equal(_point_polyline_distance(pts, path, block=1), whole)


def _car(cx, cy, yaw, length=4.6, width=1.8):
    c, s = np.cos(yaw), np.sin(yaw)
    local = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]]) * [length, width]
    return np.array([cx, cy]) + local @ np.array([[c, s], [-s, c]])


def test_vehicle_map_matching_errors_and_false_positives():
    gt = [_car(0.0, 0.0, 0.0), _car(10.0, 0.0, np.pi / 2), _car(20.0, 0.0, 0.0)]
    mapped = [
        _car(0.5, 0.0, np.pi),  # car 0 seen from behind: 0.5 m off along its axis, heading the other way
        _car(10.0, 0.2, np.pi / 2 + np.radians(4.0)),  # car 1: 0.2 m, 4°
        _car(10.0, 3.0, np.pi / 2),  # a duplicate of car 1, 3 m along it: IoU (4.6 - 3) / (4.6 + 3) < 0.3
        _car(40.0, 0.0, 0.0, 6.0, 0.3),  # a kerb taken for a vehicle
    ]
    r = vehicle_metrics(gt, mapped)
    assert (r["tp"], r["fp"], r["fn"]) == (2, 2, 1)
    assert r["precision"] == pytest.approx(0.5) and r["recall"] == pytest.approx(2 / 3)
    assert r["f1"] == pytest.approx(2 * 2 / (2 * 2 + 2 + 1))
    # centre errors 0.5 and 0.2 m; heading errors 0 (modulo pi) and 4 degrees
    assert r["centre_error_median_m"] == pytest.approx(0.35)
    assert r["centre_error_p95_m"] == pytest.approx(0.2 + 0.95 * 0.3)
    assert r["heading_error_median_rad"] == pytest.approx(np.radians(2.0))
    assert r["heading_error_p95_rad"] == pytest.approx(0.95 * np.radians(4.0))
    # IoU of car 0 with its box shifted 0.5 m along its length: (4.1 * 1.8) / (5.1 * 1.8)
    assert r["mean_iou"] > 0.3


def test_vehicle_map_iou_threshold_is_0_3():
    gt = [_car(0.0, 0.0, 0.0)]
    # shifted along the length by d: IoU = (4.6 - d) / (4.6 + d); 0.3 at d = 4.6 * 0.7 / 1.3
    d = 4.6 * 0.7 / 1.3
    assert vehicle_metrics(gt, [_car(d - 0.01, 0.0, 0.0)])["tp"] == 1
    assert vehicle_metrics(gt, [_car(d + 0.01, 0.0, 0.0)])["tp"] == 0
    empty = vehicle_metrics([], [])
    assert (empty["tp"], empty["fp"], empty["fn"], empty["precision"]) == (0, 0, 0, None)


def test_marking_colour_accuracy_is_length_weighted_on_the_marking_overlapped():
    gt = [_m((0, 0), (10, 0)), _m((0, 3), (4, 3))]
    mapped = [_m((0, 0.05), (6, 0.05)), _m((6, 0), (10, 0)), _m((0, 3), (4, 3)), _m((0, 20), (5, 20))]
    # 6 m right, 4 m wrong on the first; 4 m right on the second; the far line lies on no marking
    acc = marking_colour_accuracy(gt, ["yellow", "white"], mapped, ["yellow", "white", "white", "yellow"])
    assert acc == pytest.approx((6 + 4) / (6 + 4 + 4))
    assert marking_colour_accuracy([], [], mapped, ["white"] * 4) is None
