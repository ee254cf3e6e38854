"""sim.runs.history: the history files without ground truth (the robot's) and with it (the twin's)."""

import csv
import json

import numpy as np

from mapping.geo import LocalProjection
from mapping.history import HistoryConfig, inspect, summary
from sim.runs.history import GroundTruth, Schedule, report_md, state_table, write_history
from tests.mapping.test_history import stall, synthetic_patrols

PROJ = LocalProjection(43.4723, -80.5449)


def _inspected():
    data, truth = synthetic_patrols(np.random.default_rng(0))
    times = (8 * 3600.0, 9 * 3600.0, 10 * 3600.0)
    ins = inspect(data, times, HistoryConfig(occupancy="footprints", long_term_patrols=2))
    # which reference spot is which stall (the inspection numbers them in the order it met them)
    stall_of = {
        s: int(np.argmin([np.linalg.norm(p.mean(axis=0) - stall(i).mean(axis=0)) for i in range(4)]))
        for s, p in enumerate(ins.ref_polygons)
    }
    return data, truth, ins, Schedule(times, ("08:00", "09:00", "10:00")), stall_of


def test_history_files_without_ground_truth(tmp_path):
    data, truth, ins, schedule, stall_of = _inspected()
    path = np.array([[0.0, 0.0, -2.0], [1.0, 10.0, -2.0]])
    numbers = summary(ins)
    report = report_md(
        "spr robot patrol", ["three patrols"], (["patrol"], [["0"], ["1"], ["2"]]), ins, schedule, numbers
    )
    write_history(tmp_path, ins, data, schedule, PROJ, path, report)
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "map.geojson",
        "occupancy.csv",
        "occupancy.png",
        "report.md",
        "violations.csv",
    ]
    rows = list(csv.reader((tmp_path / "occupancy.csv").read_text().splitlines()))
    assert rows[0] == ["spot", "type", "p0@08:00", "p1@09:00", "p2@10:00"]  # no ground-truth column
    assert {stall_of[int(r[0][1:])]: r[2:] for r in rows[1:]} == dict(enumerate(truth))
    viol = list(csv.DictReader((tmp_path / "violations.csv").read_text().splitlines()))
    assert "gt_spot" not in viol[0]
    # stays of two patrols: stall 0 (patrols 0-1), stall 1 and stall 3 (1-2)
    flagged = sorted((stall_of[int(v["spot"][1:])], v["flagged_time"], v["parked_h"]) for v in viol)
    assert flagged == [(0, "09:00", "1.00"), (1, "10:00", "1.00"), (3, "10:00", "1.00")]
    feats = json.loads((tmp_path / "map.geojson").read_text())["features"]
    hist = {f["id"]: f["properties"]["history"] for f in feats if f["properties"]["kind"] == "spot"}
    assert {stall_of[int(k[1:])]: v for k, v in hist.items()} == dict(enumerate(truth))
    text = (tmp_path / "report.md").read_text()
    assert "ground-truth" not in text and "✗" not in text and "GT " not in text
    assert "- same: 3 comparisons" in text and "- different: 2 comparisons" in text
    assert (tmp_path / "occupancy.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_state_table_marks_wrong_cells_only_with_ground_truth():
    _, truth, ins, schedule, stall_of = _inspected()
    plain = state_table(ins, schedule.labels)
    assert plain.count("↓") == 3 and plain.count("■") == 2 and plain.count("●") == 7 and "✗" not in plain
    gt_states = {f"S{i}": list(row) for i, row in enumerate(truth)}
    gt_states["S2"][1] = "occupied"  # the truth disagrees with the map in one cell
    match = {s: f"S{i}" for s, i in stall_of.items()}
    table = state_table(ins, schedule.labels, GroundTruth(match, gt_states, {}))
    assert table.count("✗") == 1 and "✗(●)" in table and "| S2 |" in table
