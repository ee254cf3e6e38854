"""mapping.history.inspect on synthetic patrol data: maps in shifted frames, arrivals, departures, swaps."""

import numpy as np

from mapping.history import HistoryConfig, PatrolData, inspect, summary
from mapping.laser_inspection import LrfInspector
from mapping.patrols import segment_array, transform_xy
from mapping.spots import Spot
from perception.geometry import Pose2
from perception.types import Footprint, LineSegment
from tests.mapping.test_patrols import lot_segments, lrf_points


def stall(i: int) -> np.ndarray:
    x = 2.7 * i
    return np.array([[x, 0.0], [x + 2.7, 0.0], [x + 2.7, 5.5], [x, 5.5]])


def synthetic_patrols(rng):
    """Three patrols of four stalls in shifted map frames: PatrolData, the true states per stall."""

    # vehicle boxes in the lot frame (x0, x1, y0, y1, h), per stall index; sedan2 = same model 0.25 m deeper
    def sedan(i, dy=0.0):
        return (2.7 * i + 0.44, 2.7 * i + 2.26, 0.3 + dy, 5.0 + dy, 1.45)

    def suv(i):
        return (2.7 * i + 0.39, 2.7 * i + 2.31, 0.12, 4.87, 1.75)

    plan = [
        {0: sedan(0), 2: suv(2), 3: sedan(3)},
        {0: sedan(0), 1: suv(1), 3: sedan(3, 0.25)},
        {0: suv(0), 1: suv(1), 2: sedan(2), 3: sedan(3, 0.25)},
    ]
    truth = [
        ["occupied", "continuing", "occupied"],
        ["empty", "occupied", "continuing"],
        ["occupied", "empty", "occupied"],
        ["occupied", "occupied", "continuing"],
    ]
    segs = lot_segments()
    data = []
    for k, boxes in enumerate(plan):
        frame = Pose2(0.0, 0.0, 0.0) if k == 0 else Pose2(*rng.normal(0, [0.25, 0.25, 0.02]))
        to_map = frame.inverse()  # lot frame → this patrol's map frame
        msegs = [
            LineSegment(*map(tuple, to_map.transform_points(np.array(ab)))) for ab in segment_array(segs)
        ]
        spots = [
            Spot(transform_xy(to_map, stall(i)), "perpendicular", transform_xy(to_map, stall(i)[:2]), 0.9)
            for i in range(4)
        ]
        pts, vehicles = [], []
        for _i, b in boxes.items():
            pts.append(transform_xy(to_map, lrf_points(b, rng.uniform(0, 0.025), rng, dx=0.05)))
            c = to_map.transform_points(np.array([[(b[0] + b[1]) / 2, (b[2] + b[3]) / 2]]))[0]
            vehicles.append(Footprint(tuple(c), b[3] - b[2], b[1] - b[0], np.pi / 2 + to_map.yaw))
        data.append(
            PatrolData(tuple(msegs), tuple(spots[::-1]), tuple(vehicles), np.vstack(pts), LrfInspector())
        )
    return data, truth


def test_inspect_reproduces_states_across_shifted_maps():
    data, truth = synthetic_patrols(np.random.default_rng(0))
    ins = inspect(data, [0.0, 3600.0, 7200.0], HistoryConfig(occupancy="footprints", long_term_patrols=3))
    assert len(ins.ref_polygons) == 4  # every later spot matched a reference spot
    order = [
        int(np.argmin([np.linalg.norm(p.mean(axis=0) - stall(i).mean(axis=0)) for p in ins.ref_polygons]))
        for i in range(4)
    ]
    assert [ins.states[order[i]] for i in range(4)] == truth
    assert all(a.ok and a.residual < 0.02 for a in ins.alignments[1:])
    assert ins.violations == []  # nobody stays three patrols
    numbers = summary(ins)
    assert numbers["per_patrol"] == [
        {"empty": 1, "occupied": 3, "continuing": 0},
        {"empty": 1, "occupied": 2, "continuing": 1},
        {"empty": 0, "occupied": 2, "continuing": 2},
    ]
    c = numbers["comparisons"]
    assert c["same"]["n"] == 3 and c["different"]["n"] == 2 and c["unknown"]["n"] == 0
    assert c["same"]["max_distance_m"] < 0.1 <= c["different"]["mean_distance_m"]


def test_a_stay_of_three_patrols_is_long_term():
    data, _ = synthetic_patrols(np.random.default_rng(0))
    ins = inspect(data, [0.0, 3600.0, 7200.0], HistoryConfig(occupancy="footprints", long_term_patrols=2))
    flagged = sorted(
        (ins.ref_polygons[v.spot].mean(axis=0)[0] // 2.7, v.flagged_patrol) for v in ins.violations
    )
    # stall 0: the sedan of patrols 0-1; stall 1: the SUV of 1-2; stall 3: the deeper sedan of 1-2
    assert [(int(x), k) for x, k in flagged] == [(0, 1), (1, 2), (3, 2)]
    assert summary(ins)["long_term"][0]["patrols"] == 2
