"""sim.runs.patrols.inspect on synthetic patrol data: maps in shifted frames, arrivals, departures, swaps."""

import numpy as np

from mapping.laser_inspection import LrfInspector
from mapping.patrols import segment_array, transform_xy
from mapping.spots import Spot
from perception.geometry import Pose2
from perception.types import Footprint, LineSegment
from sim.runs.patrols import PatrolData, inspect, state_table
from sim.world.timeline import TimelineConfig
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
    ins = inspect(data, [0.0, 3600.0, 7200.0], "camera", 0.2, TimelineConfig(long_term_patrols=3))
    assert len(ins.ref_polygons) == 4  # every later spot matched a reference spot
    order = [
        int(np.argmin([np.linalg.norm(p.mean(axis=0) - stall(i).mean(axis=0)) for p in ins.ref_polygons]))
        for i in range(4)
    ]
    assert [ins.states[order[i]] for i in range(4)] == truth
    assert all(a.ok and a.residual < 0.02 for a in ins.alignments[1:])
    assert ins.violations == []  # nobody stays three patrols
    table = state_table(ins, None or _Timeline3(), {})
    assert table.count("↓") == 3 and table.count("■") == 2


class _Timeline3:
    class _P:
        def __init__(self, t):
            self.time_s = t

    patrols = [_P(0.0), _P(3600.0), _P(7200.0)]


def test_outputs_and_reinspection_round_trip(tmp_path):
    """write_outputs then --reinspect from the files alone gives the same states; the files are complete."""
    import csv
    import json

    from mapping import geojson
    from mapping.geo import LocalProjection
    from sim.runs.patrols import plan, reinspect, write_outputs
    from sim.scenario import load_scenario

    sc = load_scenario("scenarios/patrols_tiny.toml", {"patrol.patrols": 3, "timeline.events": []})
    timeline = plan(sc)
    data, truth = synthetic_patrols(np.random.default_rng(0))
    proj = LocalProjection(sc.origin.lat, sc.origin.lon)
    maps = []
    for d in data:
        feats = [
            geojson.marking_feature(f"m{i}", s.p0, s.p1, 0.1, "white", proj) for i, s in enumerate(d.segments)
        ]
        feats += [
            geojson.spot_feature(f"s{i}", s.polygon, s.type, False, proj, entrance=s.entrance)
            for i, s in enumerate(d.spots)
        ]
        feats += [geojson.vehicle_feature(f"v{i}", v.corners(), proj) for i, v in enumerate(d.vehicles)]
        maps.append(geojson.dumps(geojson.feature_collection(feats, proj)))
    path = np.array([[0.0, 0.0, -2.0], [1.0, 10.0, -2.0]])
    ins, metrics, files = write_outputs(
        sc,
        timeline,
        data,
        maps,
        tmp_path / "a",
        "camera",
        path,
        lambda k, sub: {"wall_time_s": 1.0, "sim_time_s": 1.0},
    )
    assert {
        "occupancy.csv",
        "violations.csv",
        "map.geojson",
        "metrics.json",
        "report.md",
        "occupancy.png",
        "patrol_0",
    } <= set(files)
    rows = list(csv.reader((tmp_path / "a" / "occupancy.csv").read_text().splitlines()))
    assert len(rows) == 5 and len(rows[0]) == 6
    hist = [
        f["properties"]["history"]
        for f in json.loads((tmp_path / "a" / "map.geojson").read_text())["features"]
        if f["properties"]["kind"] == "spot"
    ]
    assert sorted(map(tuple, hist)) == sorted(map(tuple, truth))
    report = (tmp_path / "a" / "report.md").read_text()
    assert "↓" in report and "■" in report and "●" in report
    ins2, metrics2, _ = reinspect(tmp_path / "a", tmp_path / "b", "camera")
    assert ins2.states == ins.states
    assert metrics2["history"]["states"] == metrics["history"]["states"]


def test_laser_inspection_patrols_switch_the_cameras_off():
    from sim.runs.patrols import patrol_scenario, plan
    from sim.scenario import load_scenario, resolve_path

    sc = load_scenario(resolve_path("patrols_tiny"))
    p = plan(sc).patrols[1]
    lrf, fused = patrol_scenario(sc, p, "lrf"), patrol_scenario(sc, p, "fused")
    assert lrf.stack.mapping.occupancy_source == "lrf" and lrf.stack.perception.cameras == ()
    assert not any(c.enabled for c in lrf.robot.sensors.cameras) and lrf.robot.sensors.lrf.enabled
    assert fused.stack.perception.cameras == sc.stack.perception.cameras
    assert all(c.enabled for c in fused.robot.sensors.cameras)
    assert lrf.appearance.sun_azimuth_deg == fused.appearance.sun_azimuth_deg == p.sun_azimuth_deg
