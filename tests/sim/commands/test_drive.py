import csv
import json
import math

import pytest
from typer.testing import CliRunner

from sim.cli import app

runner = CliRunner()


def test_drive_writes_trajectory_csv_and_png(tmp_path):
    out = tmp_path / "run"
    res = runner.invoke(
        app, ["drive", "--speed", "1.0", "--steer-deg", "20", "--seconds", "3", "--out", str(out)]
    )
    assert res.exit_code == 0, res.output
    rows = list(csv.DictReader((out / "trajectory.csv").read_text().splitlines()))
    assert list(rows[0]) == [
        "t",
        "x",
        "y",
        "yaw",
        "speed",
        "steer",
        "wheel_angle_fl",
        "wheel_angle_fr",
        "encoder_counts",
        "encoder_rpm",
        "steering_encoder",
        "drive_current_a",
        "steering_pwm",
    ]
    assert len(rows) == 151 and float(rows[-1]["t"]) == pytest.approx(3.0)
    last = rows[-1]
    assert float(last["speed"]) == pytest.approx(1.0, abs=0.05)
    assert math.degrees(float(last["steer"])) == pytest.approx(20.0, abs=0.5)
    assert float(last["yaw"]) > 0.5  # turned left
    # the encoder columns are the HAL's readings: counts grow with the distance driven
    assert int(rows[-1]["encoder_counts"]) > int(rows[50]["encoder_counts"]) > 0
    assert (out / "trajectory.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "config.resolved.toml").is_file()


def test_drive_rejects_out_of_range_setpoints(tmp_path):
    res = runner.invoke(app, ["drive", "--steer-deg", "50", "--out", str(tmp_path / "x")])
    assert res.exit_code != 0 and not (tmp_path / "x").exists()


def test_drive_rejects_a_bad_config_file(tmp_path):
    cfg = tmp_path / "robot.toml"
    cfg.write_text("[geometry]\nwheelbase = -1.0\n")
    res = runner.invoke(app, ["drive", "--config", str(cfg), "--out", str(tmp_path / "x")])
    assert res.exit_code != 0
    assert "geometry.wheelbase" in str(res.exception)


def test_bench_sim_json(tmp_path):
    res = runner.invoke(app, ["bench", "sim", "--json", "--steps", "2000", "--sim-seconds", "0.5"])
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)  # the whole of stdout (tests/sim/test_streams.py runs it in a process)
    assert data["physics_steps_per_s"] > 0 and data["physics_real_time_factor"] > 0
    assert "gl_renderer" in data
