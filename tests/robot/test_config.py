"""Config files are validated at the boundary: unknown keys, wrong types and out-of-range values are
rejected before anything runs, with the field's dotted path in a one-line error."""

import subprocess
import sys

import pytest

from robot.config import ConfigError, RobotConfig, dump_toml, load_toml, read_toml, set_dotted, validate


@pytest.mark.parametrize(
    "data,path",
    [
        ({"geometry": {"wheelbase": -0.85}}, "geometry.wheelbase"),
        ({"geometry": {"wheelbse": 0.85}}, "geometry.wheelbse: unknown key"),
        ({"control": {"speed": {"kp": "fast"}}}, "control.speed.kp"),
        ({"sensors": {"cameras": [{"name": "a"}, {"name": "a"}]}}, "camera names must be unique"),
        ({"geometry": {"body_width": 0.7}}, "body_width"),
    ],
)
def test_bad_values_name_the_field_in_one_line(data, path):
    with pytest.raises(ConfigError) as err:
        validate(RobotConfig, data, "robot.toml")
    msg = str(err.value)
    assert msg.startswith("robot.toml: ") and path in msg and "\n" not in msg


def test_toml_round_trip_and_overrides(tmp_path):
    cfg = RobotConfig()
    f = tmp_path / "robot.toml"
    f.write_text(dump_toml(cfg))
    assert load_toml(RobotConfig, f) == cfg
    assert load_toml(RobotConfig, f, {"geometry.mass": 120.0}).geometry.mass == 120.0
    assert set_dotted({"a": {"b": 1}}, "a.c.d", 2) == {"a": {"b": 1, "c": {"d": 2}}}


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        read_toml(tmp_path / "none.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[geometry\nwheelbase = ")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_toml(RobotConfig, bad)


@pytest.mark.parametrize(
    "body,field",
    [
        ("[robot.geometry]\nwheelbase = -1.0\n", "robot.geometry.wheelbase"),
        ("[robot.geometry]\nmass = 'heavy'\n", "robot.geometry.mass"),
        ("[lot]\nrowz = 3\n", "lot.rowz"),
    ],
)
def test_cli_rejects_a_bad_scenario_before_running(tmp_path, body, field):
    sc = tmp_path / "sc.toml"
    sc.write_text(body)
    r = subprocess.run(
        [sys.executable, "-m", "sim.cli", "world", str(sc), "--out", str(tmp_path / "o")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and field in lines[0]
    assert not (tmp_path / "o").exists()


def test_a_bad_segmenter_model_file_is_a_config_error(tmp_path):
    from robot.stack import PerceptionConfig, make_segmenter

    bad = tmp_path / "seg.onnx"
    bad.write_bytes(b"not an onnx file")
    for path in (bad, tmp_path / "missing.onnx"):
        with pytest.raises(ConfigError, match=r"stack\.perception\.model: .*seg\.onnx|missing\.onnx"):
            make_segmenter(PerceptionConfig(model=str(path)))
