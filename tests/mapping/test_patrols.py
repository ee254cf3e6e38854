"""mapping.patrols: map alignment, spot matching, same-vehicle comparison, histories, long-term parking."""

import math

import numpy as np

from mapping.patrols import (
    CompareConfig,
    SpotObservation,
    align_maps,
    compare_vehicles,
    long_term,
    match_spots,
    segment_array,
    spot_histories,
    state_accuracy,
    transform_xy,
)
from perception.geometry import Pose2
from perception.types import LineSegment


def lot_segments() -> list[LineSegment]:
    """Two facing rows of 8 perpendicular stalls (2.7 × 5.5 m) with back lines, 12 m apart."""
    segs = []
    for y0, y1 in ((0.0, 5.5), (12.0, 17.5)):
        for i in range(9):
            segs.append(LineSegment((2.7 * i, y0), (2.7 * i, y1)))
        segs.append(LineSegment((0.0, y0 if y0 == 0.0 else y1), (21.6, y0 if y0 == 0.0 else y1)))
    return segs


def moved(segs, pose: Pose2, rng, noise=0.0, drop=0):
    arr = segment_array(segs)
    out = []
    for k, (a, b) in enumerate(arr):
        if drop and k % drop == 0:
            continue
        p = pose.transform_points(np.array([a, b])) + rng.normal(0.0, noise, (2, 2))
        out.append(LineSegment(tuple(p[0]), tuple(p[1])))
    return out


def about_centroid(dx, dy, yaw_deg, centre):
    th = math.radians(yaw_deg)
    c, s = math.cos(th), math.sin(th)
    t = np.array(centre) - np.array([[c, -s], [s, c]]) @ np.array(centre) + [dx, dy]
    return Pose2(float(t[0]), float(t[1]), th)


def test_alignment_recovers_known_offset():
    rng = np.random.default_rng(0)
    segs = lot_segments()
    true = about_centroid(0.4, 0.3, 3.0, (10.8, 8.75))  # 0.5 m and 3° about the lot centre
    src = moved(segs, true.inverse(), rng, noise=0.01, drop=7)  # the new patrol's map, a few lines missed
    al = align_maps(src, segs)
    assert al.ok
    err = al.pose.inverse().compose(true)
    assert math.hypot(err.x, err.y) < 0.02
    assert abs(math.degrees(err.yaw)) < 0.2
    assert al.residual < 0.03
    # the unaligned maps would be far off: the test can fail
    assert math.hypot(true.x, true.y) > 0.4


def test_alignment_reports_failure_on_unrelated_maps():
    rng = np.random.default_rng(1)
    a = lot_segments()
    b = [LineSegment(tuple(rng.uniform(100, 120, 2)), tuple(rng.uniform(100, 120, 2))) for _ in range(5)]
    assert not align_maps(b, a).ok


def test_match_spots_after_alignment():
    def sq(x, y):
        return np.array([[x, y], [x + 2.7, y], [x + 2.7, y + 5.5], [x, y + 5.5]])

    ref = [sq(2.7 * i, 0) for i in range(4)]
    pose = Pose2(1.0, 0.2, 0.0)
    new = [transform_xy(pose.inverse(), p) for p in ref[::-1]]
    assert match_spots(ref, new) == []  # unaligned (1 m off), no pair reaches IoU 0.5
    pairs = match_spots(ref, new, pose=pose)
    assert [(i, j) for i, j, _ in pairs] == [(0, 3), (1, 2), (2, 1), (3, 0)]
    assert all(iou > 0.99 for *_, iou in pairs)


# --------------------------------------------------------------------------- LRF-like vehicle points
def lrf_points(box, phase, rng, noise=0.01, sensor=(-2.0, 1.3), dx=0.025, dth=math.radians(0.25)):
    """A vertical LRF driven along x at y = sensor[0], height sensor[1], scanning every ``dx`` [m] from
    x offset ``phase``; each beam ray-cast to the box's aisle face (x0..x1, y = y0, z 0..height); range
    noise. (The sensor sits below the roofs, so the face is what it sees, as in the simulation.)"""
    x0, x1, y0, _y1, h = box
    ys, zs = sensor
    xs = np.arange(x0 - 1 + phase, x1 + 1, dx)
    xs = xs[(xs >= x0) & (xs <= x1)]
    th = np.arange(-math.pi / 2, math.pi / 2, dth)
    t = (y0 - ys) / np.cos(th)
    z = zs + t * np.sin(th)
    th, t = th[(z >= 0.0) & (z <= h)], t[(z >= 0.0) & (z <= h)]
    X = np.repeat(xs, len(th))
    r = np.tile(t, len(xs)) + rng.normal(0.0, noise, len(X))
    T = np.tile(th, len(xs))
    return np.column_stack((X, ys + r * np.cos(T), zs + r * np.sin(T)))


SEDAN = (0.44, 2.26, 0.3, 5.0, 1.45)
SUV = (0.39, 2.31, 0.12, 4.87, 1.75)  # parked 0.18 m nearer the aisle


def test_same_vehicle_reobserved_is_close():
    rng = np.random.default_rng(2)
    a = lrf_points(SEDAN, 0.0, rng)
    b = lrf_points(SEDAN, 0.013, rng)  # another patrol: other scan positions, other noise
    c = compare_vehicles(a, b, axis=np.array([0.0, 1.0]))
    assert c.verdict == "same"
    assert c.mean_distance <= 0.03


def test_different_vehicle_is_far():
    rng = np.random.default_rng(3)
    a = lrf_points(SEDAN, 0.0, rng)
    other = lrf_points(SUV, 0.01, rng)
    c = compare_vehicles(a, other, axis=np.array([0.0, 1.0]))
    assert c.verdict == "different"
    assert c.mean_distance >= 0.1
    # the same model parked 0.2 m deeper into the stall is told apart by the distance alone
    x0, x1, y0, y1, h = SEDAN
    shifted = lrf_points((x0 + 0.05, x1 + 0.05, y0 + 0.2, y1 + 0.2, h), 0.005, rng)
    c2 = compare_vehicles(a, shifted, axis=np.array([0.0, 1.0]))
    assert c2.verdict == "different" and c2.mean_distance >= 0.1 and c2.size_delta < 0.25
    # parked 0.2 m sideways: the face slides along itself, the distance stays small, its ends move
    sideways = lrf_points((x0 + 0.2, x1 + 0.2, y0 + 0.02, y1 + 0.02, h), 0.01, rng)
    c3 = compare_vehicles(a, sideways, axis=np.array([0.0, 1.0]))
    assert c3.mean_distance < 0.1 and c3.verdict == "different" and "moved" in c3.reason


def test_too_few_points_is_unknown():
    rng = np.random.default_rng(4)
    a = lrf_points(SEDAN, 0.0, rng)
    c = compare_vehicles(a, a[:10], cfg=CompareConfig(min_points=30))
    assert c.verdict == "unknown" and "too few" in c.reason and math.isnan(c.mean_distance)


def test_arrive_leave_swap_reproduced_state_by_state():
    """Four spots over four patrols; the new patrols' observations come in shifted map frames."""
    rng = np.random.default_rng(5)
    boxes = {"sedan": SEDAN, "suv": SUV, "sedan2": (0.44, 2.26, 0.55, 5.25, 1.45)}
    # occupant per patrol per spot (None = empty); sedan2 = same model parked 0.25 m deeper
    plan = [
        ["sedan", None, "suv", "sedan"],
        ["sedan", "suv", None, "sedan2"],
        ["suv", "suv", "sedan", "sedan2"],
        ["suv", None, "sedan", "sedan2"],
    ]
    truth = {
        "S0": ["occupied", "continuing", "occupied", "continuing"],
        "S1": ["empty", "occupied", "continuing", "empty"],
        "S2": ["occupied", "empty", "occupied", "continuing"],
        "S3": ["occupied", "occupied", "continuing", "continuing"],
    }
    observations = []
    for _k, row in enumerate(plan):
        frame = Pose2(*rng.normal(0, [0.3, 0.3, 0.03]))  # this patrol's map frame vs the reference
        # the alignment would have recovered ``frame`` up to ~1 cm: apply an imperfect inverse
        est = frame.compose(Pose2(*rng.normal(0, [0.005, 0.005, 0.0005])))
        obs = []
        for s, name in enumerate(row):
            if name is None:
                obs.append(SpotObservation(False))
                continue
            x0, x1, y0, y1, h = boxes[name]
            off = 3.0 * s
            pts = lrf_points((x0 + off, x1 + off, y0, y1, h), rng.uniform(0, 0.025), rng)
            seen = transform_xy(frame.inverse(), pts)  # as mapped in this patrol
            obs.append(SpotObservation(True, transform_xy(est, seen)))  # back into the reference frame
        observations.append(obs)
    states, comps = spot_histories(observations, axes=[np.array([0.0, 1.0])] * 4)
    pred = {f"S{s}": states[s] for s in range(4)}
    assert pred == truth
    acc = state_accuracy(pred, truth)
    assert acc["accuracy"] == 1.0 and acc["n"] == 16
    assert comps[0][1].verdict == "same" and comps[0][2].verdict == "different"


def test_long_term_by_patrols_and_duration():
    states = [
        ["occupied", "continuing", "continuing", "continuing"],
        ["occupied", "continuing", "occupied", "continuing"],
        ["empty", "empty", "empty", "empty"],
    ]
    times = [0.0, 3600.0, 7200.0, 10800.0]
    v = long_term(states, times, max_patrols=3)
    assert [(x.spot, x.since_patrol, x.flagged_patrol, x.patrols) for x in v] == [(0, 0, 2, 4)]
    assert v[0].duration_s == 10800.0
    by_time = long_term(states, times, max_patrols=10, max_duration_s=3000.0)
    assert [(x.spot, x.since_patrol, x.flagged_patrol) for x in by_time] == [(0, 0, 1), (1, 0, 1), (1, 2, 3)]


def test_footprints_decide_when_points_are_too_few():
    def box(x, y, length, w):
        return np.array([[x, y], [x + w, y], [x + w, y + length], [x, y + length]])

    few = np.zeros((3, 3))
    obs = [
        [
            SpotObservation(True, few, box(0.4, 0.3, 4.7, 1.8)),
            SpotObservation(True, few, box(3.1, 0.3, 4.7, 1.8)),
        ],
        [
            SpotObservation(True, few, box(0.45, 0.32, 4.72, 1.8)),
            SpotObservation(True, few, box(3.1, 0.2, 5.6, 2.0)),
        ],
        [SpotObservation(True, few, None), SpotObservation(True, few, box(3.1, 0.2, 5.6, 2.0))],
    ]
    states, comps = spot_histories(obs)
    assert states == [["occupied", "continuing", "continuing"], ["occupied", "occupied", "continuing"]]
    assert "footprints" in comps[0][1].reason and comps[0][2].verdict == "unknown"


def test_local_refinement_removes_drift_near_a_spot():
    from mapping.patrols import align_local

    rng = np.random.default_rng(6)
    segs = lot_segments()
    drift = Pose2(0.04, -0.03, 0.0)  # this part of the new map is 5 cm off
    src = moved(segs, drift, rng, noise=0.005)
    loc = align_local(src, segs, centre=(5.4, 2.75), radius=6.0)
    assert loc.ok
    err = loc.pose.compose(drift)
    assert math.hypot(err.x, err.y) < 0.01 and abs(err.yaw) < math.radians(0.2)
    far = align_local(src, segs, centre=(200.0, 0.0))
    assert not far.ok


def test_local_refinement_does_not_slide_along_parallel_lines():
    """Only parallel separators near the spot (their crossing lines unmapped): the maps agree, yet ICP
    alone could slide along the lines; the correction keeps only the constrained direction."""
    from mapping.patrols import align_local
    from perception.types import LineSegment

    segs = [LineSegment((2.7 * k, 0.0), (2.7 * k, 5.5), 0.1, 5, "map") for k in range(5)]
    drift = Pose2(0.03, 0.25, 0.0)  # 3 cm across the lines, 25 cm along them
    rng = np.random.default_rng(8)
    src = moved(segs, drift, rng, noise=0.005)
    loc = align_local(src, segs, centre=(5.4, 2.75), radius=6.0)
    assert loc.ok
    fixed = loc.pose.compose(drift)
    assert abs(fixed.x) < 0.01  # across: corrected
    assert abs(fixed.y - 0.25) < 0.02 and loc.pose.yaw == 0.0  # along: left alone, not made up
