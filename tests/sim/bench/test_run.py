"""``spr bench run``'s bound: the parts of a simulated second, their sum and the share the loop reaches."""

import json
import math

import pytest
from typer.testing import CliRunner

from sim.bench.run import bound_parts, bound_summary
from sim.cli import app
from sim.scenario import load_scenario, resolve_path


def test_bound_summary_sums_the_parts_per_simulated_second():
    parts = {
        "physics": {
            "per_call_ms": 0.05,
            "per_call_cpu_ms": 0.05,
            "calls_per_s": 1000.0,
            "ms_per_sim_s": 50.0,
        },
        "camera/left/read-back": {
            "per_call_ms": 30.0,
            "per_call_cpu_ms": 31.0,
            "calls_per_s": 5.0,
            "ms_per_sim_s": 150.0,
        },
        "segment/left": {
            "per_call_ms": 60.0,
            "per_call_cpu_ms": 60.0,
            "calls_per_s": 5.0,
            "ms_per_sim_s": 300.0,
        },
    }
    b = bound_summary(parts, rtf_wall=1.5, rtf_cpu=1.2)
    assert b["ms_per_sim_s"] == pytest.approx(500.0)
    assert b["real_time_factor"] == pytest.approx(2.0)  # 1000 ms of sim time cost 500 ms
    assert b["share_reached"] == pytest.approx(0.75)
    assert b["ms_per_sim_s_cpu"] == pytest.approx(50.0 + 155.0 + 300.0)
    assert b["real_time_factor_cpu"] == pytest.approx(1000.0 / 505.0)
    assert b["share_reached_cpu"] == pytest.approx(1.2 * 505.0 / 1000.0)
    assert b["parts"] is parts
    assert bound_summary(parts, rtf_wall=1.5)["share_reached_cpu"] is None


def test_bound_parts_of_the_tiny_lot_follow_its_rates():
    sc = load_scenario(resolve_path("tiny"), {"stack.perception.cameras": ["left"]})
    parts = bound_parts(sc, repeats=2)
    cams = [c for c in sc.robot.sensors.cameras if c.enabled]
    expected = {"physics", "lidar/cast", "lrf/cast", "segment/left"}
    for c in cams:
        expected |= {f"camera/{c.name}/render", f"camera/{c.name}/read-back", f"camera/{c.name}/noise"}
    assert set(parts) == expected  # the right camera is rendered but not segmented
    assert parts["physics"]["calls_per_s"] == pytest.approx(1000.0)  # 1 ms physics step
    assert parts["lidar/cast"]["calls_per_s"] == pytest.approx(sc.robot.sensors.lidar.rate_hz)
    assert parts["lrf/cast"]["calls_per_s"] == pytest.approx(sc.robot.sensors.lrf.rate_hz)
    left = next(c for c in cams if c.name == "left")
    assert parts["camera/left/read-back"]["calls_per_s"] == pytest.approx(left.rate_hz)
    assert parts["segment/left"]["calls_per_s"] == pytest.approx(
        min(left.rate_hz, sc.stack.perception.rate_hz)
    )
    for v in parts.values():
        assert v["per_call_ms"] > 0 and v["per_call_cpu_ms"] >= 0
        assert v["ms_per_sim_s"] == pytest.approx(v["per_call_ms"] * v["calls_per_s"])


@pytest.mark.slow
def test_bench_run_json_reports_the_bound_and_the_share_reached():
    res = CliRunner().invoke(app, ["bench", "run", "tiny", "--json", "--seconds", "1", "--skip-map-scaling"])
    assert res.exit_code == 0, res.output
    p = json.loads(res.stdout)["patrol"]
    b = p["bound"]
    assert b["ms_per_sim_s"] == pytest.approx(sum(v["ms_per_sim_s"] for v in b["parts"].values()))
    assert b["real_time_factor"] == pytest.approx(1000.0 / b["ms_per_sim_s"])
    assert b["share_reached"] == pytest.approx(p["real_time_factor_wall"] / b["real_time_factor"])
    assert b["share_reached_cpu"] == pytest.approx(p["real_time_factor_cpu"] / b["real_time_factor_cpu"])
    assert math.isfinite(b["share_reached"]) and b["share_reached"] > 0
