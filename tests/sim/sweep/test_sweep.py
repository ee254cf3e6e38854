"""spr sweep: expansion and validation of sweep files, the local and Ray backends give identical per-run
results, failures (raise, time limit) are recorded while the rest finish, an interrupted sweep resumes
with only the missing runs, and the report is written.

The orchestration tests use ``toy_job`` below (cheap, deterministic from the scenario seed); the backend
equality test runs the built-in ``drive`` job (real MuJoCo) on the tiny scenario's robot.
"""

from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest

from robot.config import ConfigError
from sim.sweep.report import write_report
from sim.sweep.results import read_rows
from sim.sweep.runner import run_sweep
from sim.sweep.spec import load_sweep, sweep_from_dict

TOY = "tests.sim.sweep.test_sweep:toy_job"


def toy_job(scenario, options: dict, run_dir) -> dict:
    """Metrics from the scenario alone: speed-dependent, plus seeded noise; raises / hangs on request."""
    v = scenario.stack.patrol.follower.v_max
    if v == options.get("raise_at"):
        raise RuntimeError(f"forced failure at speed {v}")
    if v == options.get("hang_at"):
        time.sleep(600.0)
    rng = np.random.default_rng(scenario.seed)
    return {
        "toy": {"score": 2.0 * v + float(rng.normal()), "laps": scenario.stack.patrol.laps},
        "run": {"seed": scenario.seed},
    }


def toy_sweep(speeds=(0.5, 1.0, 1.5), seeds=(0, 1), **extra):
    data = {
        "name": "toy",
        "job": TOY,
        "metrics": ["toy.score", "toy.laps", "run.seed"],
        "base": {"path": "tiny"},
        "seeds": list(seeds),
        "time_limit_s": 60.0,
        "axes": [{"path": "stack.patrol.follower.v_max", "label": "speed", "values": list(speeds)}],
    }
    data.update(extra)
    return sweep_from_dict(data, "toy.toml")


def per_run(rows, names):
    return {r["key"]: tuple(r[n] for n in names) for r in rows}


# --------------------------------------------------------------------------------------------- spec
def test_expansion_offsets_ranges_and_random_axes():
    sw = sweep_from_dict(
        {
            "job": "drive",
            "base": {"path": "tiny"},
            "seeds": 2,
            "seed": 5,
            "axes": [
                {"path": "robot.sensors.cameras.0.mount.pitch_deg", "values": [-1.0, 1.0], "offset": True},
                {"path": "lot.route_offset", "range": {"start": 1.5, "stop": 2.5, "step": 0.5}},
                {
                    "path": "lot.occupancy",
                    "random": {"distribution": "uniform", "low": 0.2, "high": 0.8, "samples": 2},
                },
            ],
        }
    )
    assert len(sw.runs) == 2 * 3 * 2 * 2
    assert sw.axis_values["lot.route_offset"] == [1.5, 2.0, 2.5]
    occ = sw.axis_values["lot.occupancy"]
    assert all(0.2 <= v <= 0.8 for v in occ) and occ[0] != occ[1]
    # the same sweep file expands to the same runs (random axes and derived seeds come from `seed`)
    again = sweep_from_dict(
        {
            "job": "drive",
            "base": {"path": "tiny"},
            "seeds": 2,
            "seed": 5,
            "axes": [
                {"path": "robot.sensors.cameras.0.mount.pitch_deg", "values": [-1.0, 1.0], "offset": True},
                {"path": "lot.route_offset", "range": {"start": 1.5, "stop": 2.5, "step": 0.5}},
                {
                    "path": "lot.occupancy",
                    "random": {"distribution": "uniform", "low": 0.2, "high": 0.8, "samples": 2},
                },
            ],
        }
    )
    assert [r.key for r in again.runs] == [r.key for r in sw.runs]
    assert len({r.key for r in sw.runs}) == len(sw.runs)
    # offset: added to the base scenario's camera pitch in the resolved scenario
    from sim.scenario import load_scenario, resolve_path

    p0 = load_scenario(resolve_path("tiny")).robot.sensors.cameras[0].mount.pitch_deg
    pitches = {
        r.params["robot.sensors.cameras.0.mount.pitch_deg"]: r.scenario_data["robot"]["sensors"]["cameras"][
            0
        ]["mount"]["pitch_deg"]
        for r in sw.runs
    }
    assert pitches == {-1.0: p0 - 1.0, 1.0: p0 + 1.0}
    # the tiny scenario's own values are kept where no axis touches them
    assert all(r.scenario_data["lot"]["spots_per_row"] == 4 for r in sw.runs)


@pytest.mark.parametrize(
    "axis, needle",
    [
        (
            {"path": "robot.sensors.camera.mount.pitch_deg", "values": [1.0]},
            "robot.sensors.camera.mount.pitch_deg",
        ),
        ({"path": "lot.nonsense", "values": [1.0]}, "lot.nonsense"),
        (
            {"path": "robot.sensors.cameras.3.mount.pitch_deg", "values": [1.0]},
            "robot.sensors.cameras.3.mount.pitch_deg",
        ),
        ({"path": "lot.rows", "values": []}, "lot.rows"),
        ({"path": "lot.rows", "values": [2, 99]}, "lot.rows"),
        ({"path": "lot.rows", "range": {"start": 1, "stop": 3}}, "axes.0.range"),
        ({"path": "stack.localisation.ekf.wheelbase", "values": [1.0]}, "no field 'wheelbase'"),
        ({"path": "stack.mapping.spots.stall_widht", "values": [1.0]}, "no field 'stall_widht'"),
    ],
)
def test_bad_axes_rejected_with_one_line_naming_it(tmp_path, axis, needle):
    axes = "\n".join(f"{k} = {_toml(v)}" for k, v in axis.items())
    f = tmp_path / "bad.toml"
    f.write_text(f'job = "drive"\n[base]\npath = "tiny"\n[[axes]]\n{axes}\n')
    with pytest.raises(ConfigError) as err:
        load_sweep(f)
    msg = str(err.value)
    assert "\n" not in msg and needle in msg and str(f) in msg


def test_axes_reach_the_libraries_configs_in_the_stack():
    from robot.config import validate
    from sim.scenario import Scenario

    sw = sweep_from_dict(
        {
            "job": TOY,
            "base": {"path": "tiny"},
            "axes": [
                {"path": "stack.mapping.spots.stall_width.1", "values": [3.0, 3.4]},
                {"path": "stack.localisation.ekf.gyro_std", "values": [0.01]},
                {"path": "stack.perception.pipeline.hough.rho", "values": [0.03]},
                {"path": "stack.mapping.inspection.paint.min_support", "values": [3]},
            ],
        },
        "lib.toml",
    )
    scs = [validate(Scenario, r.scenario_data) for r in sw.runs]
    assert sorted(sc.stack.mapping.spots.stall_width for sc in scs) == [(2.2, 3.0), (2.2, 3.4)]
    for sc in scs:
        assert sc.stack.localisation.ekf.gyro_std == 0.01 and sc.stack.perception.pipeline.hough.rho == 0.03
        assert sc.stack.mapping.inspection.paint.min_support == 3 and sc.lot.spots_per_row == 4


def _toml(v):
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml(x)}" for k, x in v.items()) + " }"
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    return repr(v)


def test_shipped_sweeps_load():
    from pathlib import Path

    files = sorted((Path(__file__).resolve().parents[3] / "scenarios" / "sweeps").glob("*.toml"))
    assert len(files) >= 5
    for f in files:
        sw = load_sweep(f)
        assert len(sw.runs) >= 2 and sw.metric_names, f


# --------------------------------------------------------------------------------------------- running
@pytest.mark.slow
def test_failures_are_recorded_and_the_rest_finish(tmp_path):
    sw = toy_sweep(
        speeds=(0.5, 1.0, 1.5, 2.0),
        seeds=(0,),
        time_limit_s=4.0,
        job_options={"raise_at": 1.0, "hang_at": 1.5},
    )
    out = run_sweep(sw, tmp_path, workers=2)
    rows = {r["speed"]: r for r in read_rows(tmp_path / "results.csv")}
    assert len(rows) == 4 and sorted(out.failed) == sorted([rows[1.0]["key"], rows[1.5]["key"]])
    assert rows[1.0]["status"] == "error" and "forced failure at speed 1.0" in rows[1.0]["error"]
    assert rows[1.5]["status"] == "error" and "time limit" in rows[1.5]["error"]
    for v in (0.5, 2.0):
        assert rows[v]["status"] == "ok"
        assert math.isclose(rows[v]["toy.score"], 2.0 * v + np.random.default_rng(0).normal())
    # the failures as data: which run, the one-line error, the raised run's whole traceback
    failed = json.loads((tmp_path / "failures.json").read_text())
    assert [f["index"] for f in failed] == [rows[1.0]["index"], rows[1.5]["index"]]
    raised, timed_out = failed
    assert raised["key"] == rows[1.0]["key"] and raised["error"] == rows[1.0]["error"]
    assert raised["traceback"] == f"tracebacks/{rows[1.0]['key']}.txt" and timed_out["traceback"] is None
    text = (tmp_path / raised["traceback"]).read_text()
    assert "Traceback (most recent call last)" in text and "in toy_job" in text
    assert text.rstrip().endswith("RuntimeError: forced failure at speed 1.0")
    report = write_report(tmp_path).read_text()
    assert f"[{raised['traceback']}]({raised['traceback']})" in report
    # the same run retried and passing leaves no stale traceback
    from sim.sweep.jobs import execute
    from sim.sweep.runner import task_of

    run = next(r for r in sw.runs if r.key == raised["key"])
    task = task_of(sw, run, tmp_path)
    task["options"] = {}
    assert execute(task)["status"] == "ok" and not (tmp_path / raised["traceback"]).exists()


@pytest.mark.slow
def test_interrupted_sweep_resumes_with_only_the_missing_runs(tmp_path):
    sw = toy_sweep()

    def stop_after_two(done, total, row):
        if done >= 2:
            raise KeyboardInterrupt

    first = run_sweep(sw, tmp_path, workers=2, progress=stop_after_two)
    assert first.interrupted and len(first.executed) == 2
    done_keys = {r["key"] for r in read_rows(tmp_path / "results.csv")}
    assert done_keys == set(first.executed)
    second = run_sweep(sw, tmp_path, workers=2)
    assert not second.interrupted and second.skipped == 2
    assert set(second.executed) == {r.key for r in sw.runs} - done_keys
    rows = read_rows(tmp_path / "results.csv")
    assert len(rows) == 6 and {r["key"] for r in rows} == {r.key for r in sw.runs}
    third = run_sweep(sw, tmp_path, workers=1)
    assert third.executed == [] and third.skipped == 6
    # the report groups the 6 runs by speed, 2 seeds each
    text = write_report(tmp_path).read_text()
    assert "| speed | runs | toy.score | toy.laps | run.seed |" in text
    assert "| 1 | 2 |" in text and (tmp_path / "plots" / "toy_score__vs__speed.png").is_file()


def test_local_and_ray_give_identical_per_run_metrics(tmp_path):
    sw = sweep_from_dict(
        {
            "name": "drive6",
            "job": "drive",
            "job_options": {"seconds": 0.5, "steer_deg": 10.0},
            "base": {"path": "tiny"},
            "seeds": [0, 1],
            "time_limit_s": 600.0,
            "axes": [{"path": "stack.patrol.follower.v_max", "values": [0.5, 1.0, 1.5]}],
        },
        "drive6.toml",
    )
    assert len(sw.runs) == 6
    names = sw.metric_names
    local = run_sweep(sw, tmp_path / "local", workers=2)
    assert local.failed == [] and len(local.executed) == 6
    a = per_run(read_rows(tmp_path / "local" / "results.csv"), names)
    assert len(a) == 6 and len({v for v in a.values()}) >= 3  # the speed axis changes the result
    try:
        import ray  # noqa: F401
    except ImportError:
        pytest.skip('ray is not installed (pip install "spr-twin[cluster]"): Ray half of the test skipped')
    remote = run_sweep(sw, tmp_path / "ray", backend="ray", workers=2)
    assert remote.failed == [] and len(remote.executed) == 6
    b = per_run(read_rows(tmp_path / "ray" / "results.csv"), names)
    assert a == b


def test_cli_sweep_then_report(tmp_path):
    from typer.testing import CliRunner

    from sim.cli import app

    f = tmp_path / "toy.toml"
    f.write_text(
        f'name = "cli"\njob = "{TOY}"\njob_options = {{ raise_at = 1.0 }}\nmetrics = ["toy.score"]\n'
        '[base]\npath = "tiny"\n[[axes]]\npath = "stack.patrol.follower.v_max"\nvalues = [0.5, 1.0]\n'
    )
    out = tmp_path / "out"
    res = CliRunner().invoke(app, ["sweep", str(f), "--out", str(out), "--workers", "1"])
    assert res.exit_code == 1, res.output  # one run failed: recorded, and the exit status says so
    rows = read_rows(out / "results.csv")
    assert sorted(r["status"] for r in rows) == ["error", "ok"]
    res = CliRunner().invoke(app, ["sweep", "report", str(out)])
    assert res.exit_code == 0, res.output
    text = (out / "report.md").read_text()
    assert "## Failed runs" in text and "forced failure" in text
    res = CliRunner().invoke(app, ["sweep", str(tmp_path / "missing.toml"), "--out", str(out)])
    assert isinstance(res.exception, ConfigError) and "missing.toml" in str(res.exception)


def test_report_pools_counts_per_name():
    from sim.sweep.report import pooled_counts

    names = ["spots.per_type.angled.tp", "spots.per_type.angled.fp", "spots.per_type.angled.fn"]
    names += ["occupancy.overall." + k for k in ("tp", "tn", "fp", "fn")] + ["markings.recall", "x.tp"]
    rows = [
        dict(zip(names, [1, 0, 1, 3, 4, 0, 1, 0.9, 5])),  # a lot with two angled stalls, one missed
        dict(zip(names, [19, 1, 0, 10, 5, 1, 0, 1.0, 5])),
        dict(zip(names, [None, None, None, 0, 0, 0, 0, 1.0, 5])),  # a run that recorded no angled counts
    ]
    got = {e["name"]: e for e in pooled_counts(rows, names)}
    assert set(got) == {"spots.per_type.angled", "occupancy.overall"}  # x.tp has no fp/fn beside it
    a = got["spots.per_type.angled"]
    assert (a["tp"], a["fp"], a["fn"], a["runs"]) == (20, 1, 1, 3)
    assert a["precision"] == pytest.approx(20 / 21) and a["recall"] == pytest.approx(20 / 21)
    assert "accuracy" not in a
    o = got["occupancy.overall"]
    assert (o["tp"], o["tn"], o["fp"], o["fn"]) == (13, 9, 1, 1)
    assert o["accuracy"] == pytest.approx(22 / 24)
