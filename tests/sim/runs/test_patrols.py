"""spr patrol's outputs: the history files with ground truth, and the inspection redone from them."""

import numpy as np

from tests.mapping.test_history import synthetic_patrols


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
    assert metrics["inspection"]["spots"] == 4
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


def test_a_patrol_that_fails_is_left_out_and_recorded_and_the_others_go_on(tmp_path, monkeypatch, capsys):
    """Patrol 1 of 4 raises: patrols 0, 2 and 3 are inspected, the failure (which, the error, a traceback
    file) is in metrics.json and the report, and spr patrol exits with status 1 naming it."""
    import json
    from pathlib import Path

    import sim.runs.patrols as patrols
    from sim.cli import run_cli

    real = patrols.simulate_patrol

    def flaky(sc, p, *args, **kwargs):
        if p.index == 1:
            raise ZeroDivisionError("a defect in patrol 1")
        return real(sc, p, *args, **kwargs)

    monkeypatch.setattr(patrols, "simulate_patrol", flaky)
    text = (Path(__file__).resolve().parents[3] / "scenarios" / "patrols_tiny.toml").read_text()
    assert "duration_s = 120.0" in text
    scenario = tmp_path / "short.toml"
    scenario.write_text(text.replace("duration_s = 120.0", "duration_s = 2.0"))
    out = tmp_path / "out"
    assert run_cli(["patrol", str(scenario), "--out", str(out), "--quiet"]) == 1
    metrics = json.loads((out / "metrics.json").read_text())
    assert [m["patrol"] for m in metrics["patrols"]] == [0, 2, 3]
    (failed,) = metrics["failed_patrols"]
    assert failed["patrol"] == 1 and failed["error"].startswith("ZeroDivisionError: a defect in patrol 1 at ")
    tb = (out / failed["traceback"]).read_text()
    assert "Traceback (most recent call last)" in tb and "in flaky" in tb
    assert "patrol 1 (09:00): `ZeroDivisionError: a defect in patrol 1" in (out / "report.md").read_text()
    assert (out / "patrol_0" / "map.geojson").is_file() and (out / "patrol_2" / "map.geojson").is_file()
    # every patrol failing: nothing written, one line
    monkeypatch.setattr(patrols, "simulate_patrol", lambda *a, **k: 1 / 0)
    assert run_cli(["patrol", str(scenario), "--out", str(tmp_path / "none"), "--quiet"]) == 1
    assert not (tmp_path / "none").exists()
    assert capsys.readouterr().err.endswith(
        "spr: error: every patrol failed (patrol 0: ZeroDivisionError: division by zero at "
        f"test_patrols.py:115); nothing written to {tmp_path / 'none'}\n"
    )
