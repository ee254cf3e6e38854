"""spr tune: from deliberately poor gains the search finds a better cost, and the written TOML
reproduces it (short tests in the full MuJoCo model)."""

import csv
import math
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from robot.config import ConfigError, RobotConfig, load_toml
from sim.tune.outputs import gains_toml, write_outputs
from sim.tune.search import grid_candidates, tune
from sim.tune.trials import evaluate, plan_for

POOR = """
[control.steering]
kp = 0.6
ki = 0.0
kd = 0.0
rate_hz = 250.0
out_min = -1.0
out_max = 1.0
"""


@pytest.fixture(scope="module")
def poor_cfg(tmp_path_factory):
    p = tmp_path_factory.mktemp("poor") / "poor.toml"
    p.write_text(POOR)
    return load_toml(RobotConfig, p)


def test_plan_reference():
    sp = plan_for("speed")
    assert sp.reference([0.0, 2.9])[1] == 1.0
    assert sp.reference([3.0 + 0.125])[0] == pytest.approx(1.25)  # ramped at 2 m/s²
    assert sp.reference([3.0 + 1.0])[0] == pytest.approx(1.5)
    st = plan_for("steering")
    assert st.reference([1.9, 2.0, 3.0])[1:] == pytest.approx([math.radians(20), -math.radians(20)])


def test_grid_candidates_cover_the_box():
    g = plan_for  # noqa: F841
    base = RobotConfig().control.steering
    c = grid_candidates("steering", base, 8)
    assert len(c) == 8 and {round(x["kp"] / base.kp, 6) for x in c} == {0.1, 10.0}
    few = grid_candidates("steering", base, 3)
    assert len(few) == 3 and few[0]["kp"] != few[-1]["kp"]


def test_optuna_from_poor_gains_improves_and_toml_reproduces(poor_cfg, tmp_path):
    plan = plan_for("steering", short=True)
    res = tune(poor_cfg, "steering", "optuna", trials=6, seed=0, short=True)
    assert res.start.gains.kp == 0.6 and len(res.trials) == 7
    assert res.best.score.cost < 0.7 * res.start.score.cost
    paths = write_outputs(tmp_path, poor_cfg, res, short=True)
    assert all(p.is_file() and p.stat().st_size > 0 for p in paths.values())
    cfg2 = load_toml(RobotConfig, paths["gains"])
    assert cfg2.control.steering == res.best.gains
    again, _ = evaluate(cfg2, "steering", cfg2.control.steering, plan)
    assert again.cost == pytest.approx(res.best.score.cost, rel=1e-9)
    rows = list(csv.DictReader(Path(paths["trials"]).read_text().splitlines()))
    assert len(rows) == 7 and float(rows[0]["kp"]) == 0.6
    assert min(float(r["cost"]) for r in rows) == pytest.approx(res.best.score.cost, rel=1e-5)


def test_cli(tmp_path):
    from sim.commands import tune as tune_cmd

    app = typer.Typer()

    class G:
        pass

    G.app = app
    tune_cmd.register(G)

    @app.command("noop")
    def _noop():  # a second command keeps typer from collapsing the group
        pass

    (tmp_path / "poor.toml").write_text(POOR)
    out = tmp_path / "out"
    r = CliRunner().invoke(
        app,
        [
            "tune",
            "steering",
            "--trials",
            "1",
            "--short",
            "--from",
            str(tmp_path / "poor.toml"),
            "--out",
            str(out),
        ],
    )
    assert r.exit_code == 0, r.output
    assert (out / "gains.toml").is_file() and (out / "step_response.png").is_file()
    assert "[control.steering]" in (out / "gains.toml").read_text()
    r = CliRunner().invoke(app, ["tune", "yaw", "--out", str(out)])
    assert isinstance(r.exception, ConfigError)
    for bad in (["speed", "--steps", "square"], ["steering", "--steps", "raw"]):
        r = CliRunner().invoke(app, ["tune", *bad, "--out", str(tmp_path / "bad")])
        assert isinstance(r.exception, ConfigError) and "--steps" in str(r.exception)
        assert not (tmp_path / "bad").exists()


def test_raw_speed_steps_report_the_floor(tmp_path):
    res = tune(RobotConfig(), "speed", "grid", trials=1, short=True, raw_steps=True)
    for tr in res.trials:
        assert 0.04 < tr.score.rmse_floor <= tr.score.rmse
    paths = write_outputs(tmp_path, RobotConfig(), res, short=True, raw_steps=True)
    head = paths["gains"].read_text().splitlines()[0]
    assert "raw steps, short" in head and "floor" in head
    assert "rmse_floor" in paths["trials"].read_text().splitlines()[0]
    assert math.isinf(plan_for("speed", raw_steps=True).ramp)
    with pytest.raises(ValueError, match="speed test only"):
        plan_for("steering", raw_steps=True)


def test_gains_toml_round_trip(tmp_path):
    g = RobotConfig().control.speed
    p = tmp_path / "g.toml"
    p.write_text(gains_toml("speed", g))
    assert load_toml(RobotConfig, p).control.speed == g
