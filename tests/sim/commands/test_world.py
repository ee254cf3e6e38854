"""``spr world``: writes a compilable world.xml, valid ground truth, route.json and top.png; fails cleanly."""

from __future__ import annotations

import json

import mujoco
import pytest
import typer
from typer.testing import CliRunner

from mapping import geojson
from robot.config import ConfigError
from sim.commands import world as world_cmd
from sim.scenario import SCENARIOS_DIR, load_scenario


def _app():
    app = typer.Typer()

    class Groups:
        pass

    Groups.app = app
    world_cmd.register(Groups)

    @app.callback()
    def _root() -> None:
        pass

    return app


def _run(*args):
    return CliRunner().invoke(_app(), ["world", *args])


def test_world_command_writes_everything(tmp_path):
    out = tmp_path / "w"
    res = _run("tiny", "--out", str(out))
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in out.iterdir()) == [
        "asphalt.png",
        "camera_left.png",
        "camera_right.png",
        "groundtruth.geojson",
        "route.json",
        "top.png",
        "world.xml",
    ]
    import cv2

    view = cv2.imread(str(out / "camera_left.png"))
    assert view is not None and view.shape == (480, 640, 3) and view.std() > 5  # a real render, not a blank
    model = mujoco.MjModel.from_xml_path(str(out / "world.xml"))
    assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "spr/chassis") >= 0
    fc = json.loads((out / "groundtruth.geojson").read_text())
    assert geojson.problems(fc) == []
    n_spots = sum(f["properties"]["kind"] == "spot" for f in fc["features"])
    assert 6 <= n_spots <= 10
    png = (out / "top.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    assert json.loads((out / "route.json").read_text())["closed"] is True


@pytest.mark.slow
def test_same_seed_same_bytes_other_seed_differs(tmp_path):
    for name, seed in (("a", "3"), ("b", "3"), ("c", "4")):
        assert (
            _run("tiny", "--seed", seed, "--layout", "angled", "--out", str(tmp_path / name)).exit_code == 0
        )
    for f in ("world.xml", "groundtruth.geojson"):
        a, b, c = ((tmp_path / n / f).read_bytes() for n in "abc")
        assert a == b and a != c


def test_hard_appearance_option(tmp_path):
    assert _run("tiny", "--appearance", "hard", "--out", str(tmp_path / "h")).exit_code == 0
    model = mujoco.MjModel.from_xml_path(str(tmp_path / "h" / "world.xml"))
    assert model.vis.quality.shadowsize == 2048
    d = model.light_dir[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_LIGHT, "static/sun")]
    assert -d[2] < 0.35  # sun below ~20° elevation


@pytest.mark.parametrize(
    "args,needle",
    [
        (["--layout", "hexagonal"], "lot.layout"),
        (["--appearance", "noon"], "appearance.preset"),
    ],
)
def test_bad_options_fail_before_writing(tmp_path, args, needle):
    out = tmp_path / "nothing"
    res = _run("tiny", *args, "--out", str(out))
    assert res.exit_code != 0 and isinstance(res.exception, ConfigError)
    assert needle in str(res.exception) and "\n" not in str(res.exception)
    assert not out.exists()


@pytest.mark.parametrize(
    "lot_toml,needle",
    [
        ("rows = 0", "zero spots"),
        ("stall_width = 40.0\nlength = 30.0", "larger than the lot"),
        ("layout = 'diagonal'", "lot.layout"),
    ],
)
def test_impossible_scenarios_fail_with_one_line(tmp_path, lot_toml, needle):
    sc = tmp_path / "bad.toml"
    sc.write_text(f"name = 'bad'\n[lot]\n{lot_toml}\n")
    out = tmp_path / "out"
    res = _run(str(sc), "--out", str(out))
    assert isinstance(res.exception, ConfigError), res.output
    msg = str(res.exception)
    assert needle in msg and "\n" not in msg and "bad.toml" in msg
    assert not out.exists()


def test_default_scenario_is_the_file_and_a_mixed_lot():
    assert load_scenario(None) == load_scenario(SCENARIOS_DIR / "default.toml")
    sc = load_scenario(None)
    assert sc.lot.layout == "mixed"
    from sim.world.lot import generate_lot

    lot = generate_lot(sc.lot, sc.rngs()[0])
    assert 40 <= len(lot.spots) <= 80
    assert {s.type for s in lot.spots} == {"perpendicular", "angled", "parallel", "cluster2x2"}
    tiny = load_scenario(SCENARIOS_DIR / "tiny.toml", {"seed": 9})
    assert tiny.seed == 9 and tiny.name == "tiny"
