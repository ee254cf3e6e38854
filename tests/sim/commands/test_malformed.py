"""The malformed-input corpus (tests/data/malformed/): every file goes through the command that reads it and
gives exit status 2, exactly one line on stderr naming the file and what is wrong in it (the field, the
value), no traceback, and nothing written.

TOML files say in their first line what is wrong with them; JSON has no comments, so the layouts' cases
are described here, beside what their error must name."""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

import pytest

from sim.cli import run_cli

CORPUS = Path(__file__).resolve().parents[2] / "data" / "malformed"
HANG_S = 120  # [s] a command still busy after this long has accepted its file (or hangs on it)

# file -> what the one line must name besides the file: the field and/or the value
EXPECTED = {
    # layouts (GeoJSON, spr world --from-geojson)
    "layout_coordinates_strings.geojson": "'-80.5449'",  # a marking's positions given as strings
    "layout_deep.geojson": "nested too deep",  # thousands of nested arrays
    "layout_empty.geojson": "not JSON",  # an empty file
    "layout_entrance_strings.geojson": "entrance",  # a spot's entrance given as strings
    "layout_features_object.geojson": "features",  # features as an object, not a list
    "layout_infinity.geojson": "-inf",  # an origin at -Infinity longitude
    "layout_kind_list.geojson": "['marking']",  # a kind given as a list
    "layout_nan.geojson": "nan",  # a NaN latitude in a marking
    "layout_no_coordinates.geojson": "no coordinates",  # a geometry without coordinates
    "layout_not_json.geojson": "not JSON",  # cut off in the middle
    "layout_occupied_string.geojson": "'yes'",  # occupied given as a string
    "layout_origin_string.geojson": "'43.4723'",  # an origin latitude given as a string
    "layout_polygon_two_points.geojson": "at least 4 positions",  # a spot polygon of two points
    "layout_projected.geojson": "WGS84",  # projected metres instead of lon/lat degrees
    "layout_properties_string.geojson": "'marking'",  # properties as a string
    "layout_ragged.geojson": "[-80.5449]",  # a position of one number
    "layout_top_array.geojson": "FeatureCollection",  # a JSON array instead of a FeatureCollection
    "layout_width_negative.geojson": "width_m",  # a negative marking width
    # robot configs (spr robot run)
    "robot_baud_string.toml": "real.vesc.baud",
    "robot_fault_on_real.toml": "faults",
    "robot_fault_unknown_camera.toml": "faults.0.camera",
    "robot_max_speed_negative.toml": "robot.control.max_speed",
    "robot_one_waypoint.toml": "route.waypoints",
    "robot_route_missing.toml": "no_such_route.csv",
    "robot_start_nan.toml": "start.x",
    "robot_topic_number.toml": "replay.topics.lidar",
    "robot_waypoint_string.toml": "route.waypoints.1.0",
    # scenarios (spr run)
    "scenario_bev_nan.toml": "stack.perception.bev_far",
    "scenario_covered_longer_than_cover.toml": "stack.mapping.covered",
    "scenario_junction_overshoot_negative.toml": "overshoot=-1.0",
    "scenario_camera_looks_up.toml": "robot.sensors.cameras.0.mount",
    "scenario_camera_mount_nan.toml": "robot.sensors.cameras.0.mount.pitch_deg",
    "scenario_camera_no_lens.toml": "robot.sensors.cameras.0.distortion",
    "scenario_camera_underground.toml": "z = -0.5",
    "scenario_cameras_table.toml": "robot.sensors.cameras",
    "scenario_control_dt.toml": "robot.control.dt",
    "scenario_duplicate_key.toml": "line 3",
    "scenario_duration_bool.toml": "duration_s",
    "scenario_estop_bool.toml": "stack.safety.estop_category",
    "scenario_fault_after_end.toml": "faults.0.start_s",
    "scenario_fault_negative_start.toml": "faults.0.start_s",
    "scenario_fault_no_sensor.toml": "faults.0",
    "scenario_fault_unknown.toml": "'smoke'",
    "scenario_fault_unknown_camera.toml": "'front'",
    "scenario_layout_bad.toml": "layout_ragged.geojson",
    "scenario_layout_missing.toml": "no_such_lot.geojson",
    "scenario_layout_unknown.toml": "'circle'",
    "scenario_library_field_string.toml": "stack.mapping.spots.stall_width.0",
    "scenario_noise_inf.toml": "robot.sensors.gnss.noise_std",
    "scenario_not_toml.toml": "not valid TOML",
    "scenario_not_utf8.toml": "utf-8",
    "scenario_occupancy_negative.toml": "lot.occupancy",
    "scenario_origin_out_of_range.toml": "origin.lat",
    "scenario_preset_number.toml": "appearance.preset",
    "scenario_rows_float.toml": "lot.rows",
    "scenario_rows_fraction.toml": "lot.rows",
    "scenario_seed_float.toml": "seed",
    "scenario_seed_string.toml": "'3'",
    "scenario_speed_string.toml": "stack.patrol.follower.v_max",
    "scenario_table_as_number.toml": "robot.geometry",
    "scenario_toml_time.toml": "timeline.start_time",
    "scenario_unknown_camera.toml": "['front']",
    "scenario_unknown_key.toml": "lot.rowz",
    # sweeps (spr sweep)
    "sweep_axis_path.toml": "lot.nope",
    "sweep_axis_value.toml": "'three'",
    "sweep_base_missing.toml": "no_such_base",
    "sweep_billion.toml": "1,000,000,000 runs",
    "sweep_job_unknown.toml": "'nope'",
    "sweep_not_toml.toml": "not valid TOML",
    "sweep_option_string.toml": "seconds",
    "sweep_repeats_zero.toml": "repeats",
    "sweep_seeds_string.toml": "seeds",
    "sweep_step_zero.toml": "step 0.0",
    "sweep_tiny_step.toml": "1,500,000,001 runs",
    "sweep_unknown_metric.toml": "'spots.f1'",
}


def command(path: Path, out: Path) -> list[str]:
    """The ``spr`` arguments that read ``path``, writing into ``out``."""
    kind = path.name.split("_", 1)[0]
    if kind == "scenario":
        return ["run", str(path), "--out", str(out), "--quiet"]
    if kind == "layout":
        return ["world", "--from-geojson", str(path), "--out", str(out)]
    if kind == "sweep":
        return ["sweep", str(path), "--out", str(out)]
    assert kind == "robot", path
    if path.name == "robot_fault_on_real.toml":  # faults are for the replay backend
        return ["robot", "run", "--config", str(path), "--backend", "real", "--out", str(out), "--quiet"]
    log = out.parent / "no-such-log.mcap"  # a config that were accepted would fail on the log instead
    return ["robot", "run", "--config", str(path), "--backend", "replay", "--log", str(log)] + [
        "--out",
        str(out),
    ]


class Hung(Exception):
    pass


def _hung(signum, frame):
    raise Hung


def corpus() -> list[Path]:
    return sorted(p for p in CORPUS.iterdir() if p.is_file())


def test_the_corpus_is_the_list_of_cases_and_each_toml_file_says_what_is_wrong():
    assert [p.name for p in corpus()] == sorted(EXPECTED)
    for p in corpus():
        if p.suffix == ".toml":
            first = p.read_bytes().split(b"\n", 1)[0].decode()
            assert first.startswith("# ") and len(first) > 10, p.name


def check_refusal(path: Path, status: int, stdout: str, stderr: str, work: Path) -> None:
    lines = stderr.splitlines()
    assert status == 2, f"{path.name}: exit {status}, stderr {stderr!r}"
    assert len(lines) == 1, f"{path.name}: {len(lines)} lines on stderr: {stderr!r}"
    line = lines[0]
    assert line.startswith("spr: error: ") and str(path) in line, line
    assert EXPECTED[path.name] in line, line
    assert "Traceback" not in stdout + stderr
    assert sorted(work.iterdir()) == [], f"{path.name}: wrote {sorted(work.iterdir())}"


@pytest.mark.parametrize("path", corpus(), ids=lambda p: p.name)
def test_each_malformed_file_is_one_line_exit_2_and_nothing_written(path, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)  # nothing may appear in the working folder either
    work = tmp_path / "work"
    work.mkdir()
    before = signal.signal(signal.SIGALRM, _hung)
    signal.alarm(HANG_S)
    try:
        status = run_cli(command(path, work / "out"))
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, before)
    captured = capsys.readouterr()
    check_refusal(path, status, captured.out, captured.err, work)
    assert sorted(tmp_path.iterdir()) == [work]


@pytest.mark.slow
@pytest.mark.parametrize(
    "name",
    [
        "scenario_seed_string.toml",
        "layout_no_coordinates.geojson",
        "robot_start_nan.toml",
        "sweep_billion.toml",
    ],
)
def test_the_console_script_refuses_the_same_way(name, tmp_path):
    """One file of each kind through ``python -m sim.cli`` in a process of its own: the entry point's
    logging and signal set-up add nothing to the one line."""
    path = CORPUS / name
    work = tmp_path / "work"
    work.mkdir()
    p = subprocess.run(
        [sys.executable, "-m", "sim.cli", *command(path, work / "out")],
        capture_output=True,
        text=True,
        timeout=HANG_S,
        cwd=tmp_path,
    )
    check_refusal(path, p.returncode, p.stdout, p.stderr, work)


# ------------------------------------------------------------------------------------- unseen inputs
# no value of the resolved default takes one of these (the fields that take inf default to it, and a dump
# leaves infinite floats out)
NEVER = (float("nan"), float("inf"), -float("inf"), {"a": 1})
OTHERS = ("x", True, -1, 0, 2.5, 1e300, [], [1, "a"], "")  # some field may take one; any other refuses it


def leaves(data: dict, path: str = "") -> list[str]:
    """The dotted paths of the values (not tables) in ``data``."""
    out = []
    for k, v in data.items():
        p = f"{path}.{k}" if path else k
        out += leaves(v, p) if isinstance(v, dict) else [p]
    return out


@pytest.mark.parametrize("model", ["scenario", "robot.toml"])
def test_values_no_corpus_file_tries_are_accepted_or_one_line_errors_naming_the_field(model):
    """Random fields of the resolved default, each set to a random wrong value: the file is refused in
    one line naming the field (or accepted, where the value is one the field takes); never a traceback,
    never NaN, infinity or a table accepted for a value."""
    import tomllib

    import numpy as np

    from robot.config import ConfigError, dump_toml, set_dotted, validate
    from robot.runner import RobotRunConfig
    from sim.scenario import Scenario, load_scenario

    cls = Scenario if model == "scenario" else RobotRunConfig
    default = load_scenario(None) if model == "scenario" else validate(RobotRunConfig, {})
    base = tomllib.loads(dump_toml(default))
    paths = leaves(base)
    rng = np.random.default_rng(22)
    refused = 0
    for _ in range(300):
        path = paths[rng.integers(len(paths))]
        values = NEVER + OTHERS
        value = values[rng.integers(len(values))]
        try:
            validate(cls, set_dotted(base, path, value), "f.toml")
        except ConfigError as err:
            refused += 1
            text = str(err)
            assert "\n" not in text and text.startswith("f.toml: "), text
            assert path.split(".")[0] in text, (path, value, text)
        else:
            assert not isinstance(value, dict), (path, value)
            assert not (isinstance(value, float) and not np.isfinite(value)), (path, value)
    assert refused > 150  # most random values are wrong somewhere
