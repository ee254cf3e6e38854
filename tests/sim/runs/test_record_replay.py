"""``spr record`` → ``spr robot run --backend replay``: the same map from the same frames; bad logs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from mapping.geo import LocalProjection
from robot.config import ConfigError
from robot.logwriter import recorded_log_config
from robot.replay import ReplayConfig, ReplayRobot, ReplayTopics
from tests.realdata import HUSKY_BAG, real_data_folder

SCENARIO = """
name = "tiny-rr"
seed = 1
duration_s = 4.0

[lot]
layout = "perpendicular"
rows = 2
spots_per_row = 4
occupancy = 0.5
buildings = 1
end_aisle_width = 7.5

[[robot.sensors.cameras]]
name = "left"
width = 320
height = 240
rate_hz = 5.0
mount = { x = 0.5, y = 0.26, z = 1.0, pitch_deg = 28.0, yaw_deg = 90.0 }

[[robot.sensors.cameras]]
name = "right"
width = 320
height = 240
rate_hz = 5.0
mount = { x = 0.5, y = -0.26, z = 1.0, pitch_deg = 28.0, yaw_deg = -90.0 }

[stack.perception]
segmenter = "classical"
"""


def _app():
    from sim.commands import record, robot

    app, robot_app = typer.Typer(), typer.Typer()
    app.add_typer(robot_app, name="robot")

    class Groups:
        pass

    Groups.app, Groups.robot = app, robot_app
    record.register(Groups)
    robot.register(Groups)

    @app.callback()
    def _root() -> None:
        pass

    return app


def _invoke(*args):
    return CliRunner().invoke(_app(), [str(a) for a in args])


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    d = tmp_path_factory.mktemp("rr")
    (d / "tiny.toml").write_text(SCENARIO)
    res = _invoke("record", d / "tiny.toml", "--out", d / "log", "--quiet")
    assert res.exit_code == 0, res.output
    return d


def _map(path: Path, proj: LocalProjection):
    """Markings as (N, 2, 2) endpoints [m] and spots as (type, occupied, (4, 2) polygon [m])."""
    feats = json.loads(path.read_text())["features"]
    kind = lambda f: f["properties"]["kind"]  # noqa: E731
    marks = [proj.to_local(f["geometry"]["coordinates"]) for f in feats if kind(f) == "marking"]
    spots = [
        (f["properties"]["type"], f["properties"]["occupied"], proj.to_local(f["geometry"]["coordinates"][0]))
        for f in feats
        if kind(f) == "spot"
    ]
    return marks, spots


def test_recorded_sim_run_replays_to_the_same_map(recorded):
    d = recorded
    assert (d / "log" / "metadata.yaml").is_file() and (d / "log.robot.toml").is_file()
    res = _invoke(
        "robot",
        "run",
        "--config",
        d / "log.robot.toml",
        "--backend",
        "replay",
        "--log",
        d / "log",
        "--out",
        d / "replay",
        "--quiet",
    )
    assert res.exit_code == 0, res.output
    run = json.loads((d / "replay" / "run.json").read_text())
    assert run["stopped_by"] == "log end" and run["perception_frames"] > 0
    assert run["faults"] == []  # every topic the recorded config maps is in the log
    from robot.runner import load_run_config

    cfg = load_run_config(d / "log.robot.toml")
    proj = LocalProjection(cfg.origin.lat, cfg.origin.lon)
    marks_sim, spots_sim = _map(d / "log.map.geojson", proj)
    marks_rep, spots_rep = _map(d / "replay" / "map.geojson", proj)
    assert len(marks_sim) >= 4 and len(spots_sim) >= 1  # the run saw something worth comparing
    assert len(marks_rep) == len(marks_sim) and len(spots_rep) == len(spots_sim)
    for a, b in zip(marks_sim, marks_rep):
        assert np.abs(a - b).max() < 0.01  # endpoints within 1 cm
    for (ta, oa, pa), (tb, ob, pb) in zip(spots_sim, spots_rep):
        assert ta == tb and oa == ob and np.abs(pa - pb).max() < 0.01


def test_a_log_without_the_cameras_degrades_and_says_so(recorded, tmp_path):
    d = recorded
    cfg_text = (d / "log.robot.toml").read_text()
    cfg_text += (
        '\n[replay]\noptional = ["/camera/left/image_raw", "/nocam"]\n'
        '[replay.topics]\nlidar = "/scan"\nimu = "/imu/data"\njoints = "/joint_states"\n'
        'cameras = { left = "/nocam" }\n'
    )
    (tmp_path / "robot.toml").write_text(cfg_text)
    res = _invoke(
        "robot",
        "run",
        "--config",
        tmp_path / "robot.toml",
        "--backend",
        "replay",
        "--log",
        d / "log",
        "--out",
        tmp_path / "out",
        "--quiet",
        "--duration",
        "1.0",
    )
    assert res.exit_code == 0, res.output
    run = json.loads((tmp_path / "out" / "run.json").read_text())
    assert run["stopped_by"] == "duration" and run["perception_frames"] == 0 and run["segments"] == 0
    assert any("/nocam" in f[2] and "running without it" in f[2] for f in run["faults"])


def test_a_replay_that_fails_part_way_keeps_the_map_so_far_and_the_failure(recorded, tmp_path, monkeypatch):
    from robot.stack import Stack
    from sim.runs.outputs import RunFailed, partial_dir, read_marker
    from sim.runs.robot import run_robot

    step, calls = Stack.step, []

    def failing(self, frame):
        calls.append(frame.stamp)
        if len(calls) == 50:
            raise ZeroDivisionError("a defect")
        return step(self, frame)

    monkeypatch.setattr(Stack, "step", failing)
    out = tmp_path / "out"
    d = recorded
    with pytest.raises(RunFailed, match=r"failed at t = .* \(ZeroDivisionError: a defect\)"):
        run_robot(d / "log.robot.toml", "replay", d / "log", None, "mcap", out, None)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.partial"]
    part = partial_dir(out)
    assert read_marker(part) == {"command": "robot run", "complete": False}
    record = json.loads((part / "run.json").read_text())
    assert record["backend"] == "replay" and record["stopped_by"] == "error"
    assert record["failed_at_s"] == pytest.approx(calls[-1], abs=0.01)
    assert record["error"] == "ZeroDivisionError: a defect" and isinstance(record["faults"], list)
    assert json.loads((part / "map.geojson").read_text())["type"] == "FeatureCollection"


def test_unknown_message_type_is_named(tmp_path):
    from robot.logwriter import LogWriter

    w = LogWriter(tmp_path / "chat", "mcap")
    T = w.typestore.types["std_msgs/msg/String"]
    w._write("/chatter", "std_msgs/msg/String", T(data="hello"), 0.1)
    path = w.close()
    with pytest.raises(ConfigError, match="/chatter has unsupported type std_msgs/msg/String"):
        ReplayRobot(ReplayConfig(topics=ReplayTopics(imu="/chatter")), path)


def test_truncated_recording_fails_clearly_or_degrades(recorded, tmp_path):
    import shutil

    d = recorded
    cut = tmp_path / "cut"
    shutil.copytree(d / "log", cut)
    (mcap,) = cut.glob("*.mcap")
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 3])
    res = _invoke(
        "robot",
        "run",
        "--config",
        d / "log.robot.toml",
        "--backend",
        "replay",
        "--log",
        cut,
        "--out",
        tmp_path / "out",
        "--quiet",
        "--duration",
        "2.0",
    )
    if res.exit_code == 0:  # degraded: the frames before the cut were replayed, the cut is reported
        run = json.loads((tmp_path / "out" / "run.json").read_text())
        assert run["ticks"] > 0 and any("log ends early" in f[2] for f in run["faults"]), run["faults"]
    else:
        assert isinstance(res.exception, (ConfigError, SystemExit))
        assert "cut" in str(res.exception) + res.output


def test_record_refuses_a_bad_format(tmp_path):
    res = _invoke("record", "tiny", "--out", tmp_path / "x", "--format", "zip")
    assert res.exit_code != 0 and "zip" in res.output
    res = _invoke("robot", "run", "--config", tmp_path / "none.toml", "--backend", "replay")
    assert res.exit_code != 0 and "--log" in res.output


def test_check_validates_a_config_without_hardware(tmp_path):
    example = Path(__file__).resolve().parents[3] / "robot" / "examples" / "robot.toml"
    res = _invoke("robot", "run", "--config", example, "--check")
    assert res.exit_code == 0 and "is valid" in res.output and "vesc" in res.output, res.output
    bad = tmp_path / "robot.toml"
    bad.write_text(example.read_text().replace("pole_pairs = 7", "pole_pairs = 0"))
    res = _invoke("robot", "run", "--config", bad, "--check")
    assert isinstance(res.exception, ConfigError) and "real.vesc.pole_pairs" in str(res.exception)
    assert "\n" not in str(res.exception)


def test_robot_run_on_the_real_backend_against_emulated_devices(tmp_path):
    """`spr robot run --backend real` opens the ports (pyserial on pseudo-terminals), runs the stack,
    commands reach the VESC and the MCU, and --record writes a log that replays."""
    from robot.drivers import steering_mcu as mcu
    from robot.drivers import vesc
    from tests.robot.test_scip import UtmEmulator
    from tests.robot.test_steering_mcu import McuEmulator
    from tests.robot.test_vesc import VescEmulator

    live_mcu, live_lidar = McuEmulator().live(McuEmulator.PERIOD), UtmEmulator().live(UtmEmulator.PERIOD)
    with VescEmulator() as v, live_mcu as m, live_lidar as lidar:
        v.rpm = 0.0
        (tmp_path / "robot.toml").write_text(
            "[robot.sensors]\ncameras = []\n"
            '[stack.perception]\ncameras = []\nsegmenter = "classical"\n'
            f'[real.vesc]\nport = "{v.port}"\n[real.steering]\nport = "{m.port}"\n'
            f'[real.lidar]\nport = "{lidar.port}"\n'
            "[route]\nwaypoints = [[0.0, 0.0], [20.0, 0.0]]\n"
        )
        res = _invoke(
            "robot",
            "run",
            "--config",
            tmp_path / "robot.toml",
            "--duration",
            "1.0",
            "--record",
            tmp_path / "rec",
            "--out",
            tmp_path / "out",
            "--quiet",
        )
        assert res.exit_code == 0, res.output
    run = json.loads((tmp_path / "out" / "run.json").read_text())
    assert run["backend"] == "real" and run["stopped_by"] == "duration" and run["ticks"] > 20
    # (a device may be reported silent for a moment at start-up on a loaded machine: not asserted)
    ids = (vesc.CommPacketId.COMM_SET_CURRENT, vesc.CommPacketId.COMM_SET_CURRENT_BRAKE)
    sets = [c for c in v.commands if c[0] in ids]
    assert len(sets) > 20 and sets[-1][0] == vesc.CommPacketId.COMM_SET_CURRENT  # the last: close() -> 0 A
    assert any(c[0] == vesc.CommPacketId.COMM_SET_CURRENT and c != vesc.cmd_set_current(0.0) for c in sets)
    assert sum(f[0] == mcu.MsgType.SET_PWM for f in m.frames) > 20
    assert b"QT" in lidar.lines  # laser off on close
    r = ReplayRobot(recorded_log_config(()), tmp_path / "rec")
    r.sleep_until(r.clock() + 10.0)
    seen = set()
    for _ in range(200):  # a read delivers at most one message per field, in log order
        f = r.read()
        seen |= {k for k in ("drive", "steering", "lidar") if getattr(f, k) is not None}
    r.close()
    assert seen == {"drive", "steering", "lidar"}


HUSKY = real_data_folder() / HUSKY_BAG


@pytest.mark.skipif(not HUSKY.exists(), reason=f"real data not found at {HUSKY}")
def test_the_stack_runs_on_a_real_robot_log(tmp_path):
    """robot/examples/husky_replay.toml: odometry + IMU + GNSS of a Husky, replayed to the log's end with
    no route; the trajectories, the final pose and what the estimator fused are written; the estimate
    ends on the last fix."""
    example = Path(__file__).resolve().parents[3] / "robot" / "examples" / "husky_replay.toml"
    res = _invoke(
        "robot", "run", "--config", example, "--backend", "replay", "--log", HUSKY, "--out", tmp_path / "out"
    )
    assert res.exit_code == 0, res.output
    out = tmp_path / "out"
    run = json.loads((out / "run.json").read_text())
    assert run["stopped_by"] == "log end" and run["faults"] == [] and run["time_s"] > 390.0
    loc = run["localisation"]
    assert loc["readings"] == {"gnss": 989, "imu": 11865, "odometry": 3952}  # every message of the log
    assert loc["ekf"]["gnss fused"] > 900 and loc["ekf"]["bias standstill"] > 0 and not loc["gnss_alarm"]
    assert loc["replay"]["topics"]["/fix"] == {"read": 989, "delivered": 989}
    for name in ("trajectory.tum", "trajectory_ekf.tum"):
        rows = np.loadtxt(out / name)
        assert rows.shape[1] == 8 and np.all(np.diff(rows[:, 0]) > 0)  # TUM: t x y z qx qy qz qw
        np.testing.assert_allclose(np.hypot(rows[:, 6], rows[:, 7]), 1.0, atol=1e-5)
    assert "## What the EKF did with them" in (out / "localisation.md").read_text()
    from robot.runner import load_run_config

    cfg = load_run_config(example)
    proj = LocalProjection(cfg.origin.lat, cfg.origin.lon)
    end = loc["final_pose"]
    r = ReplayRobot(ReplayConfig(topics=ReplayTopics(gnss="/fix")), HUSKY)
    r.sleep_until(r.end_time)
    last = None
    while not r.finished:
        last = r.read().gnss or last
    r.close()
    end_gnss = proj.to_local([[last.lon, last.lat]])[0]
    assert np.hypot(end["x"] - end_gnss[0], end["y"] - end_gnss[1]) < 3.0
    assert np.hypot(*proj.to_local([[end["lon"], end["lat"]]])[0] - (end["x"], end["y"])) < 1e-3
    assert "spr robot run:" in res.output and "final pose" in res.output


def test_robot_run_does_not_need_mujoco(recorded, tmp_path):
    """The robot side starts without the simulator: replaying a log imports no MuJoCo."""
    import subprocess
    import sys

    d = recorded
    code = (
        "import sys\n"
        "from pathlib import Path\n"
        "from sim.runs.robot import run_robot\n"
        f"r = run_robot(Path({str(d / 'log.robot.toml')!r}), 'replay', Path({str(d / 'log')!r}),\n"
        f"              None, 'mcap', Path({str(tmp_path / 'out')!r}), 0.5)\n"
        "assert r['ticks'] > 100, r\n"
        "print('mujoco' in sys.modules)\n"
    )
    res = subprocess.run(
        [sys.executable, "-W", "ignore", "-c", code],
        capture_output=True,
        text=True,
        cwd=Path(__file__).resolve().parents[3],
        timeout=300,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.strip().splitlines()[-1] == "False"


# ------------------------------------------------------------------------------------------ repeated patrols
PATROLS = """
name = "patrols-row"
seed = 1
duration_s = 24.0  # row A seen from the south aisle; past 23 s, where a summed tick clock once slipped

[lot]
layout = "perpendicular"
rows = 1
spots_per_row = 4
occupied = ["A01", "A02", "A04"]
buildings = 1
end_aisle_width = 7.5

[patrol]
patrols = 4
interval_s = 3600.0

[timeline]
start_time = "08:00"
random = false
long_term_patrols = 3

[[timeline.events]]
patrol = 1
spot = "A01"
action = "leave"

[[timeline.events]]
patrol = 1
spot = "A03"
action = "arrive"
size_class = "suv"

[[timeline.events]]
patrol = 2
spot = "A02"
action = "replace"
same_model = true

[[timeline.events]]
patrol = 2
spot = "A04"
action = "replace"
size_class = "pickup"

[[timeline.events]]
patrol = 3
spot = "A01"
action = "arrive"
"""
TIMES = ("08:00", "09:00", "10:00", "11:00")


def _robot_patrol(config, logs, out, *extra):
    args = ["robot", "patrol", "--config", config, "--out", out, "--quiet", *extra]
    for log in logs:
        args += ["--log", log]
    return _invoke(*args)


@pytest.fixture(scope="module")
def patrols(tmp_path_factory):
    """Four twin patrols of a timeline (laser inspection mode: no rendering), each recorded to a log by
    ``spr patrol --record``; then ``spr robot patrol`` on the four logs."""
    from sim.runs.patrols import run_patrols
    from sim.scenario import load_scenario

    d = tmp_path_factory.mktemp("patrols")
    (d / "row.toml").write_text(PATROLS)
    twin = run_patrols(load_scenario(d / "row.toml"), d / "twin", "lrf", record=d / "logs")
    logs = [d / "logs" / f"patrol_{k}" for k in range(4)]
    times = [a for t in TIMES for a in ("--time", t)]
    res = _robot_patrol(d / "logs" / "patrol_0.robot.toml", logs, d / "robot", *times)
    assert res.exit_code == 0, res.output
    return d, twin, logs


def _approx(x, abs_tol: float = 1e-9):
    """``x`` with every float compared to 1e-6 relative or ``abs_tol`` (nested dicts and lists)."""
    if isinstance(x, dict):
        return {k: _approx(v, abs_tol) for k, v in x.items()}
    if isinstance(x, list):
        return [_approx(v, abs_tol) for v in x]
    return pytest.approx(x, rel=1e-6, abs=abs_tol) if isinstance(x, float) else x


def _csv(path: Path) -> list[list[str]]:
    import csv

    return list(csv.reader(path.read_text().splitlines()))


def _same_lines(marks_a, marks_b, width: float = 0.1) -> bool:
    """Every marking of ``marks_a`` lies along one of ``marks_b``: the shorter of the two within ``width``
    [m] (a painted line's width) of the longer over 90 % of its length."""
    from shapely.geometry import LineString

    def along(a, b) -> bool:
        short, long_ = sorted((LineString(a), LineString(b)), key=lambda g: g.length)
        return short.intersection(long_.buffer(width)).length >= 0.9 * short.length

    return all(any(along(a, b) for b in marks_b) for a in marks_a)


def test_four_replayed_patrols_give_the_twins_history(patrols):
    d, twin, logs = patrols
    truth = twin.timeline.states()
    # the twin's own history is worth comparing: every state, a same-model re-park, a long stay
    assert {s for row in twin.inspection.states for s in row} == {"empty", "occupied", "continuing"}
    assert truth["A02"] == ["occupied", "continuing", "occupied", "continuing"]
    assert len(twin.inspection.violations) >= 1
    # each replayed patrol mapped what its twin run mapped (the log feeds the stack tick for tick): the
    # laser's points the same to the float precision of the logs' wall-clock stamps (1.8e9 s: 0.24 µs);
    # the paint lines fitted through them are the same lines, though a fit's ends may differ where the
    # paint returns are sparse (the fit's choices follow sub-µs differences of the poses)
    from robot.runner import load_run_config

    cfg = load_run_config(d / "logs" / "patrol_0.robot.toml")
    proj = LocalProjection(cfg.origin.lat, cfg.origin.lon)
    for k, log in enumerate(logs):
        sim_pts, rep_pts = (
            np.load(p / "lrf_points.npz") for p in (d / "twin" / f"patrol_{k}", d / "robot" / f"patrol_{k}")
        )
        for key in ("object_points", "ground_cells"):
            assert (
                sim_pts[key].shape == rep_pts[key].shape and np.abs(sim_pts[key] - rep_pts[key]).max() < 1e-5
            )
        marks_sim, spots_sim = _map(Path(f"{log}.map.geojson"), proj)
        marks_rep, spots_rep = _map(d / "robot" / f"patrol_{k}" / "map.geojson", proj)
        assert len(marks_rep) == len(marks_sim) >= 4 and len(spots_rep) == len(spots_sim) >= 1
        assert _same_lines(marks_sim, marks_rep) and _same_lines(marks_rep, marks_sim)
        for ta, oa, pa in spots_sim:  # the same spots, wherever their polygon's ring starts
            tb, ob, pb = min(spots_rep, key=lambda s: np.linalg.norm(s[2][:-1].mean(0) - pa[:-1].mean(0)))
            assert ta == tb and oa == ob and np.linalg.norm(pb[:-1].mean(0) - pa[:-1].mean(0)) < 0.1
    # the history: the same state per spot and patrol, the same long-term parking
    twin_rows = _csv(d / "twin" / "occupancy.csv")
    robot_rows = _csv(d / "robot" / "occupancy.csv")
    assert twin_rows[0][:3] == ["spot", "gt_spot", "type"] and robot_rows[0][:2] == ["spot", "type"]
    assert [r[:1] + r[2:] for r in twin_rows] == robot_rows  # all but the ground-truth column
    assert [r[:1] + r[2:] for r in _csv(d / "twin" / "violations.csv")] == _csv(
        d / "robot" / "violations.csv"
    )
    summary = json.loads((d / "robot" / "summary.json").read_text())
    twin_metrics = json.loads((d / "twin" / "metrics.json").read_text())
    # the same counts; distances between patrols' vehicles to 1 cm (the spots' polygons follow the lines)
    assert summary["inspection"] == _approx(twin_metrics["inspection"], abs_tol=0.01)
    assert (
        summary["occupancy_source"] == "lrf"
        and [p["stopped_by"] for p in summary["patrols"]] == ["log end"] * 4
    )
    hist = {
        f["id"]: f["properties"]["history"]
        for f in json.loads((d / "robot" / "map.geojson").read_text())["features"]
        if f["properties"]["kind"] == "spot"
    }
    assert hist == {f"s{s}": row for s, row in enumerate(twin.inspection.states)}
    report = (d / "robot" / "report.md").read_text()
    assert "↓" in report and "## Long-term parking" in report and "ground-truth" not in report


def test_robot_patrol_refuses_bad_input_before_replaying(patrols, tmp_path):
    d, _, logs = patrols
    config = d / "logs" / "patrol_0.robot.toml"
    out = tmp_path / "out"

    def refused(*args, logs=logs, match):
        res = _robot_patrol(config, logs, out, *args)
        assert isinstance(res.exception, ConfigError), res.output
        assert match in str(res.exception) and "\n" not in str(res.exception), str(res.exception)
        assert not out.exists()  # nothing written

    refused(logs=logs[:1], match="at least 2 logs")
    refused(logs=[logs[0], tmp_path / "nolog"], match="nolog: no such file")
    refused(logs=[logs[1], logs[0]], match="is not after patrol 0")  # the logs' own times tell the order
    refused("--time", "08:00", "--time", "09:00", match="2 times for 4 logs")
    refused(*[a for t in ("08:00", "10:00", "09:00", "11:00") for a in ("--time", t)], match="patrol 2")
    refused("--time", "8h", *[a for t in TIMES[1:] for a in ("--time", t)], match="--time: '8h'")
    refused(
        "--long-term-patrols", "0", *[a for t in TIMES for a in ("--time", t)], match="--long-term-patrols"
    )
    # a log recorded with another stack than --config's
    other = tmp_path / "other"
    other.mkdir()
    (other / "patrol_1").symlink_to(logs[1], target_is_directory=True)
    text = Path(f"{logs[1]}.robot.toml").read_text()
    import tomllib

    import tomli_w

    data = tomllib.loads(text)
    data["stack"]["mapping"].setdefault("occupancy", {})["overlap_threshold"] = 0.3
    (other / "patrol_1.robot.toml").write_text(tomli_w.dumps(data))
    refused(logs=[logs[0], other / "patrol_1"], match="stack.mapping.occupancy")


def test_robot_patrol_errors_are_one_line_with_exit_status_2(patrols, tmp_path):
    import subprocess
    import sys

    d, _, logs = patrols
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "sim.cli",
            "robot",
            "patrol",
            "--config",
            str(d / "logs" / "patrol_0.robot.toml"),
        ]
        + ["--log", str(logs[0]), "--out", str(tmp_path / "out")],
        capture_output=True,
        text=True,
        cwd=Path(__file__).resolve().parents[3],
        timeout=300,
    )
    assert res.returncode == 2
    assert res.stderr.strip() == "spr: error: --log: repeated patrols need at least 2 logs, got 1"
    assert not (tmp_path / "out").exists()


def test_recorded_logs_are_stamped_at_the_patrols_wall_clock_time(patrols):
    """Each patrol's log starts at its time of day of the scenario's date (2026, day 172: 21 June), in UTC
    from the local solar time at the origin (lon −80.5449°: 5 h 22 min 11 s behind)."""
    import datetime

    from rosbags.highlevel import AnyReader

    _, _, logs = patrols
    starts = []
    for log in logs:
        with AnyReader([log]) as r:
            starts.append(r.start_time * 1e-9)
            (tf,) = [c for c in r.connections if c.topic == "/tf_static"]
            (_, _, raw), *_ = list(r.messages(connections=[tf]))
            frames = {t.child_frame_id for t in r.deserialize(raw, tf.msgtype).transforms}
        assert frames == {"lidar", "lrf", "imu", "gnss"}  # laser mode: the cameras are off
    utc = [datetime.datetime.fromtimestamp(t, datetime.UTC) for t in starts]
    assert [u.strftime("%Y-%m-%d %H:%M:%S") for u in utc] == [
        f"2026-06-21 {h}:22:11" for h in (13, 14, 15, 16)
    ]


def test_patrol_times_from_the_logs_or_given():
    from sim.runs.robot import _schedule

    logs = [Path("a"), Path("b")]
    unix = _schedule([1_766_390_400.0, 1_766_394_000.5], None, logs)  # 2025-12-22 08:00 and 09:00 UTC
    assert unix.labels == ("2025-12-22 08:00:00", "2025-12-22 09:00:00") and not unix.time_of_day
    boot = _schedule([120.0, 3720.0], None, logs)  # a robot's clock since boot
    assert boot.labels == ("120 s", "3720 s") and boot.times_s == (120.0, 3720.0)
    given = _schedule([0.0, 0.0], ["08:00", "09:30"], logs)
    assert given.times_s == (28800.0, 34200.0) and given.labels == ("08:00", "09:30") and given.time_of_day
    with pytest.raises(ConfigError, match="give the logs in patrol order, or their times with --time"):
        _schedule([3720.0, 120.0], None, logs)


def test_a_recorded_twin_run_replays_to_the_same_frames_tick_for_tick(tmp_path):
    """Every tick of a short twin run (laser mode) against the replay of its log: the same readings, each
    with its own stamp (the drive encoder is read every 10 ms, the steering encoder every tick: 4 ms)."""
    from robot.runner import TickReplay
    from sim.runs.patrol import simulate
    from sim.runs.record import log_epoch, recording
    from sim.scenario import load_scenario, with_occupancy_source

    (tmp_path / "row.toml").write_text(PATROLS)
    sc = with_occupancy_source(load_scenario(tmp_path / "row.toml"), "lrf").model_copy(
        update={"duration_s": 1.0}
    )
    twin = []
    with recording(sc, tmp_path / "log", time_of_day_s=8 * 3600.0) as hook:
        simulate(sc, frame_hook=lambda f: (twin.append(f), hook(f)))
    offset = log_epoch(sc, 8 * 3600.0)
    dt = sc.robot.control.dt
    robot = TickReplay(ReplayRobot(recorded_log_config(()), tmp_path / "log"), dt)
    t0, replayed = robot.clock(), []
    while True:
        replayed.append(robot.read())
        if robot.finished:
            break
        robot.sleep_until(t0 + len(replayed) * dt)
    robot.close()
    assert t0 == offset and len(replayed) == len(twin) == round(1.0 / dt)
    fields = ("imu", "gnss", "lidar", "lrf", "drive", "steering")
    assert sum(a.drive is not None and a.drive.stamp != a.steering.stamp for a in twin) >= 10
    for a, b in zip(twin, replayed, strict=True):
        assert [f for f in fields if getattr(a, f) is not None] == [f for f in fields if getattr(b, f)]
        for f in fields:
            ra, rb = getattr(a, f), getattr(b, f)
            if ra is not None:
                assert rb.stamp - offset == pytest.approx(ra.stamp, abs=1e-6), (a.stamp, f)
        assert b.steering.angle == a.steering.angle
        if a.drive is not None:
            assert b.drive.position_counts == a.drive.position_counts
        if a.imu is not None:
            assert b.imu.gyro == pytest.approx(a.imu.gyro, abs=1e-12)
