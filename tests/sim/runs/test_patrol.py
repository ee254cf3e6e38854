"""`spr run` end to end on a tiny lot, kept short (a few tens of sim seconds): every output
(docs/architecture.md, Outputs), valid GeoJSON, plausible metrics that an independent scorer
reproduces from the two files; bad input."""

import json
import subprocess
import sys

import numpy as np
import pytest

from mapping import geojson
from sim.runs.patrol import run, simulate
from sim.scenario import load_scenario, resolve_path
from tests.sim.eval.test_independent_scorer import independent_score

SHORT = {"duration_s": 25.0, "stack.perception.segmenter": "classical"}


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "out"
    sc = load_scenario(resolve_path("tiny"), SHORT)
    return out, run(sc, out, rerun=out.parent / "run.rrd")


@pytest.mark.slow
def test_short_run_writes_every_output(short_run):
    out, _res = short_run
    names = sorted(p.name for p in out.iterdir())
    assert names == [
        ".spr.json",  # the marker: an spr run output, complete
        "config.resolved.toml",
        "groundtruth.geojson",
        "map.geojson",
        "map.png",
        "metrics.json",
        "report.md",
        "trajectory_ekf.tum",
        "trajectory_est.tum",
        "trajectory_true.tum",
    ]
    assert (out.parent / "run.rrd").read_bytes()[:4] == b"RRF2"
    for name in ("map.geojson", "groundtruth.geojson"):
        fc = json.loads((out / name).read_text())
        assert geojson.problems(fc) == [], name
        assert fc["origin"] == {"lat": pytest.approx(43.4723), "lon": pytest.approx(-80.5449)}
    fc = json.loads((out / "map.geojson").read_text())
    kinds = {f["properties"]["kind"] for f in fc["features"]}
    assert {"marking", "path"} <= kinds
    assert (out / "map.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = (out / "report.md").read_text()
    assert "## Spots" in report and "map.png" in report and "## Vehicle map" in report
    # the resolved config is a valid scenario that reproduces this one
    again = load_scenario(out / "config.resolved.toml")
    assert again.duration_s == 25.0 and again.stack.perception.segmenter == "classical"


@pytest.mark.slow
def test_short_run_metrics_are_plausible_and_independently_reproduced(short_run):
    out, _res = short_run
    m = json.loads((out / "metrics.json").read_text())
    assert m["run"]["sim_time_s"] == pytest.approx(25.0, abs=0.01)
    loc = m["localisation"]["stack"]
    assert loc["ate_rmse_m"] < 0.3 and loc["heading_rmse_rad"] < 0.05
    dr = m["localisation"]["dead_reckoning"]  # the SLAM-free baseline, from the same run
    assert dr["n"] == loc["n"] and dr["ate_rmse_m"] > 0
    assert m["localisation"]["ate_improvement"] == pytest.approx(dr["ate_rmse_m"] / loc["ate_rmse_m"])
    assert m["control"]["cross_track_rmse_m"] < 0.3
    assert m["markings"]["n_mapped"] > 0 and m["markings"]["precision"] > 0.3
    theirs = independent_score(out / "map.geojson", out / "groundtruth.geojson")
    assert theirs["markings"]["recall"] == pytest.approx(m["markings"]["recall"], abs=1e-6)
    assert theirs["markings"]["precision"] == pytest.approx(m["markings"]["precision"], abs=1e-6)
    for k in ("tp", "fp", "fn"):
        assert theirs["spots"]["overall"][k] == m["spots"]["overall"][k]
    # the vehicle map is scored; the tiny lot's white paint is mapped white
    v = m["vehicles"]
    assert v["tp"] + v["fn"] == m["counts"]["groundtruth"]["vehicle"]
    assert v["tp"] + v["fp"] == m["counts"]["map"]["vehicle"]
    assert m["markings"]["colour_accuracy"] >= 0.9


@pytest.mark.slow
def test_the_trajectory_files_give_the_ate_of_metrics_json(short_run):
    """Associated by time stamp as evo associates them (nearest within 10 ms, no alignment), the shipped
    TUM files give metrics.json's ATE; the map's path carries its times."""
    from sim.eval.trajectory import read_tum

    out, res = short_run
    m = json.loads((out / "metrics.json").read_text())["localisation"]
    t_true, true = read_tum(out / "trajectory_true.tum")
    np.testing.assert_allclose(t_true, res.truth[:, 0], atol=1e-6)
    for name, key in (("est", "stack"), ("ekf", "dead_reckoning")):
        t_est, est = read_tum(out / f"trajectory_{name}.tum")
        j = np.abs(t_est[None, :] - t_true[:, None]).argmin(axis=1)
        near = np.abs(t_est[j] - t_true) <= 0.01
        e = np.linalg.norm(est[j[near], :2] - true[near, :2], axis=1)
        assert near.sum() == m[key]["n"]
        assert float(np.sqrt(np.mean(e**2))) == pytest.approx(m[key]["ate_rmse_m"], abs=1e-6)
    (path,) = [f for f in json.loads((out / "map.geojson").read_text())["features"] if f["id"] == "path"]
    times = path["properties"]["times_s"]
    assert len(times) == len(path["geometry"]["coordinates"]) and np.all(np.diff(times) > 0)
    assert times[0] == pytest.approx(res.snapshot.path[0, 0]) and times[-1] <= res.sim_time


@pytest.mark.slow
def test_the_recording_stamps_the_true_pose_at_the_truths_time(short_run):
    from tests.robot.test_recorder import _rows

    out, res = short_run
    rows = _rows(out.parent / "run.rrd")
    t_rec = np.array([t for t, r in rows["/map/true/pose"] if t is not None])
    xy = np.array([r["Arrows2D:origins"][0] for t, r in rows["/map/true/pose"] if t is not None])
    assert len(t_rec) >= 0.09 * res.sim_time * 10  # about every 0.1 s
    k = np.abs(res.truth[None, :, 0] - t_rec[:, None]).argmin(axis=1)
    assert np.abs(res.truth[k, 0] - t_rec).max() < 1e-6  # logged at the instant it is the truth of
    np.testing.assert_allclose(xy, res.truth[k, 1:3], atol=1e-4)


def test_interrupted_run_leaves_no_outputs(tmp_path):
    sc = load_scenario(resolve_path("tiny"), {**SHORT, "duration_s": 5.0})

    def interrupt(fraction, t):
        if t > 1.0:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run(sc, tmp_path / "out", progress=interrupt)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_same_seed_same_patrol_and_map():
    sc = load_scenario(resolve_path("tiny"), {**SHORT, "duration_s": 4.0})
    a, b = simulate(sc), simulate(sc)
    np.testing.assert_array_equal(a.truth, b.truth)
    np.testing.assert_array_equal(a.snapshot.path, b.snapshot.path)
    assert [(s.p0, s.p1) for s in a.snapshot.segments] == [(s.p0, s.p1) for s in b.snapshot.segments]


def test_the_scenarios_stack_settings_drive_the_patrol():
    """``[stack.patrol]`` and ``robot.control.dt`` are what the patrol runs with (nothing overrides them),
    and the scenario has no second spelling of them."""
    from robot.config import ConfigError

    over = {"stack.patrol.laps": 3, "stack.patrol.follower.v_max": 0.8, "robot.control.dt": 0.008}
    res = simulate(load_scenario(resolve_path("tiny"), {**SHORT, "duration_s": 0.4, **over}))
    patrol = res.stack.patrol
    assert patrol.cfg.laps == 3 and patrol.progress().laps == 3
    assert patrol.speeds.max() == pytest.approx(0.8)
    np.testing.assert_allclose(np.diff(res.snapshot.path[:, 0]), 0.008, atol=1e-9)
    for key in ("patrol.laps", "patrol.speed"):
        with pytest.raises(ConfigError, match=rf"{key}: unknown key"):
            load_scenario(resolve_path("tiny"), {key: 2})
    with pytest.raises(ConfigError, match=r"robot.control.dt: period 0.0025 s is not a whole multiple"):
        simulate(load_scenario(resolve_path("tiny"), {**SHORT, "robot.control.dt": 0.0025}))


def test_print_config_prints_the_resolved_scenario_and_runs_nothing(tmp_path):
    import tomllib

    from robot.config import dump_toml, validate
    from sim.scenario import Scenario, with_occupancy_source

    out = tmp_path / "o"
    r = _spr(
        "run",
        "tiny",
        "--seed",
        "5",
        "--occupancy-source",
        "lrf",
        "--print-config",
        "--out",
        str(out),
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stderr
    sc = with_occupancy_source(load_scenario(resolve_path("tiny"), {"seed": 5}), "lrf")
    assert r.stdout == dump_toml(sc)
    assert validate(Scenario, tomllib.loads(r.stdout)) == sc
    assert list(tmp_path.iterdir()) == []


def test_pipelined_option_sets_two_perception_workers(tmp_path):
    import tomllib

    r = _spr("run", "tiny", "--pipelined", "--print-config", "--out", str(tmp_path / "o"), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert tomllib.loads(r.stdout)["stack"]["perception"]["workers"] == 2
    assert load_scenario(resolve_path("tiny")).stack.perception.workers == 1  # serial unless asked
    assert list(tmp_path.iterdir()) == []


def _spr(*args, cwd):
    return subprocess.run(
        [sys.executable, "-m", "sim.cli", *args], capture_output=True, text=True, cwd=cwd, timeout=300
    )


def test_bad_input_fails_with_one_line_and_writes_nothing(tmp_path):
    r = _spr("run", str(tmp_path / "nope.toml"), "--out", str(tmp_path / "o1"), cwd=tmp_path)
    assert r.returncode != 0 and "nope.toml" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    bad = tmp_path / "bad.toml"
    bad.write_text('[lot]\nlayout = "hexagonal"\n')
    r = _spr("run", str(bad), "--out", str(tmp_path / "o2"), cwd=tmp_path)
    assert r.returncode != 0 and "lot.layout" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    f = tmp_path / "afile"
    f.write_text("x")
    r = _spr("run", "tiny", "--out", str(f), cwd=tmp_path)
    assert r.returncode != 0 and "not a folder" in r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "bad.toml"]


@pytest.mark.slow
def test_laser_inspection_mode_maps_and_finds_spots_from_the_lrf_alone():
    """occupancy_source = "lrf": the markings and spots of the snapshot come from the LRF's guideline map
    (paint returns), not the camera line map; after the whole patrol of the tiny lot (62 s) every stall
    is found and its occupancy is right. (Part way through, a stall seen in part can come out too deep
    and take the next row's car: the test runs the patrol to its end.)"""
    from sim.eval.metrics import match_spots
    from sim.scenario import with_occupancy_source

    sc = with_occupancy_source(load_scenario(resolve_path("tiny"), {"duration_s": 70.0}), "lrf")
    res = simulate(sc)
    snap, stack = res.snapshot, res.stack
    assert stack.laser_only and stack.perception_frames == 0  # no camera ran
    assert [(s.p0, s.p1) for s in snap.segments] == [(s.p0, s.p1) for s in stack.inspector.marking_segments()]
    assert stack.done
    pairs = match_spots([np.asarray(s.polygon) for s in res.lot.spots], [s.polygon for s in snap.spots])
    assert len(pairs) == len(res.lot.spots) == len(snap.spots) == 8
    taken = {v.spot_id for v in res.lot.vehicles}
    for g, d, iou in pairs:
        assert iou > 0.9 and snap.occupied[d] == (res.lot.spots[g].id in taken)


def test_occupancy_source_option():
    from robot.config import ConfigError
    from sim.scenario import with_occupancy_source

    base = load_scenario(resolve_path("tiny"))
    sc = with_occupancy_source(base, "camera")
    assert (
        sc.stack.perception.vehicle_source == "camera" and sc.stack.mapping.occupancy_source == "footprints"
    )
    assert sc.stack.perception.cameras == base.stack.perception.cameras
    lrf = with_occupancy_source(base, "lrf")
    assert lrf.stack.mapping.occupancy_source == "lrf" and lrf.stack.perception.vehicle_source == "none"
    assert lrf.stack.perception.cameras == () and not any(c.enabled for c in lrf.robot.sensors.cameras)
    with pytest.raises(ConfigError, match="occupancy-source"):
        with_occupancy_source(base, "sonar")


SHORT_TINY = """name = "tiny-short"
duration_s = 4.0
[lot]
layout = "perpendicular"
rows = 2
spots_per_row = 4
occupancy = 0.5
buildings = 1
end_aisle_width = 7.5
"""

TIMING = ("wall_time_s", "real_time_factor", "timing_s")


@pytest.mark.slow
def test_same_seed_same_outputs_and_no_warning(tmp_path):
    """``spr run`` twice with the same seed, each in a fresh process: identical map.geojson and metrics.json
    (timing fields apart), and neither run prints a warning of any kind."""
    sc = tmp_path / "short.toml"
    sc.write_text(SHORT_TINY)
    outs = []
    for k in range(2):
        out = tmp_path / f"out{k}"
        r = subprocess.run(
            [sys.executable, "-m", "sim.cli", "run", str(sc), "--seed", "7", "--out", str(out), "--quiet"],
            capture_output=True,
            text=True,
            timeout=300,
            cwd=tmp_path,
        )
        assert r.returncode == 0, r.stderr
        assert "warning" not in (r.stdout + r.stderr).lower(), r.stdout + r.stderr
        outs.append(out)
    a, b = outs
    assert (a / "map.geojson").read_bytes() == (b / "map.geojson").read_bytes()
    ma, mb = (json.loads((o / "metrics.json").read_text()) for o in outs)
    for m in (ma, mb):
        for key in TIMING:
            m["run"].pop(key)
    assert ma == mb


def test_a_run_that_fails_part_way_keeps_what_it_had_and_the_failure(tmp_path, monkeypatch):
    """A defect in the middle of a patrol: the earlier output stays, ``OUT.partial`` holds the map so
    far and run.json with when and what failed (the traceback too), nothing half-written is left."""
    from robot.stack import Stack
    from sim.runs.outputs import RunFailed, output_dir, partial_dir, read_marker

    out = tmp_path / "out"
    with output_dir(out, "run") as tmp:
        (tmp / "metrics.json").write_text("earlier")
    step, calls = Stack.step, []

    def failing(self, frame):
        calls.append(frame.stamp)
        if len(calls) == 100:
            raise ZeroDivisionError("a defect")
        return step(self, frame)

    monkeypatch.setattr(Stack, "step", failing)
    with pytest.raises(RunFailed, match=r"failed at t = 0\.40 s \(ZeroDivisionError: a defect\)"):
        run(load_scenario(resolve_path("tiny"), SHORT), out, snapshot_every=0.0)
    assert (out / "metrics.json").read_text() == "earlier"
    part = partial_dir(out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out", "out.partial"]
    assert read_marker(part) == {"command": "run", "complete": False}
    record = json.loads((part / "run.json").read_text())
    assert record["complete"] is False and record["stopped_by"] == "error"
    assert record["failed_at_s"] == pytest.approx(99 * 0.004)
    assert record["error"] == "ZeroDivisionError: a defect" and "failing" in "".join(record["traceback"])
    assert isinstance(record["faults"], list)
    fc = json.loads((part / "map.geojson").read_text())
    assert fc["type"] == "FeatureCollection"
    assert {"groundtruth.geojson", "metrics.json", "config.resolved.toml"} <= {p.name for p in part.iterdir()}


def test_spr_run_reports_a_failed_run_in_one_line(tmp_path, monkeypatch, capsys):
    import sim.runs.patrol
    from sim.cli import run_cli
    from sim.runs.outputs import RunFailed

    def failed(*args, **kwargs):
        raise RunFailed("the run failed at t = 3.00 s (ValueError: x); what it had is in OUT.partial")

    monkeypatch.setattr(sim.runs.patrol, "run", failed)
    assert run_cli(["run", "tiny", "--out", str(tmp_path / "out"), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert err == "spr: error: the run failed at t = 3.00 s (ValueError: x); what it had is in OUT.partial\n"


class _FakeSensor:
    def __init__(self, field, name):
        self.field, self.name, self.closed = field, name, False

    def close(self):
        self.closed = True


def _fake_sensors():
    return [_FakeSensor("cameras", "left"), _FakeSensor("cameras", "right"), _FakeSensor("lidar", "lidar")]


def test_cameras_nobody_reads_are_not_rendered():
    from types import SimpleNamespace

    from robot.faults import FaultConfig
    from sim.runs.patrol import _consumed

    sc = load_scenario(resolve_path("tiny"), {"stack.perception.cameras": ["left"]})
    camera_stack, laser_stack = SimpleNamespace(laser_only=False), SimpleNamespace(laser_only=True)
    sensors = _fake_sensors()
    kept = _consumed(sensors, camera_stack, sc, None, None)
    assert [s.name for s in kept] == ["left", "lidar"]
    assert [s.closed for s in sensors] == [False, True, False]
    assert [s.name for s in _consumed(_fake_sensors(), laser_stack, sc, None, None)] == ["lidar"]
    # whoever sees the frames, or a fault aimed at a camera, keeps the cameras
    assert len(_consumed(_fake_sensors(), laser_stack, sc, print, None)) == 3
    assert len(_consumed(_fake_sensors(), laser_stack, sc, None, print)) == 3
    fault = FaultConfig(what="blackout", sensor="camera", camera="right", start_s=1.0, duration_s=1.0)
    faulty = sc.model_copy(update={"faults": (fault,)})
    assert [s.name for s in _consumed(_fake_sensors(), camera_stack, faulty, None, None)] == [
        "left",
        "right",
        "lidar",
    ]
