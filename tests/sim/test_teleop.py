"""spr teleop: the keyboard loop drives the sim through the low-level loops and safety layer; without
a tty the command exits with a one-line error."""

import math

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from robot.config import ConfigError, RobotConfig
from robot.teleop import drive_session
from sim.backend import SimRobot
from sim.commands import teleop as teleop_cmd
from sim.world.robot_model import flat_scene_spec


@pytest.mark.parametrize("category", [0, 1])
def test_session_with_scripted_keys(category):
    from robot.safety import SafetyConfig

    cfg = RobotConfig()
    cfg = cfg.model_copy(update={"sensors": cfg.sensors.model_copy(update={"cameras": ()})})
    model = flat_scene_spec(cfg).compile()
    robot = SimRobot(model, cfg, np.random.default_rng(0))
    script = {0.0: b"wwww", 2.0: b"\x1b[D\x1b[D", 4.0: b"e", 5.0: b"r", 5.5: b"w", 6.5: b"q"}
    sent, lines, seen = set(), [], {}

    def keys() -> bytes:
        t = robot.clock()
        for k, v in script.items():
            if t >= k and k not in sent:
                sent.add(k)
                return v
        return b""

    def show(line: str) -> None:
        lines.append(line)
        t = robot.clock()
        for mark in (3.9, 4.9, 6.4):
            if t >= mark and mark not in seen:
                seen[mark] = (robot.ground_truth(), line)

    res = drive_session(
        robot,
        cfg,
        keys,
        show,
        t_max=20.0,
        realtime=False,
        clock=robot.clock,
        safety_params=SafetyConfig(estop_category=category),
    )
    robot.close()
    assert res["teleop"].quit and robot.clock() < 7.0
    truth, line = seen[3.9]
    assert truth.speed == pytest.approx(1.0, abs=0.05) and truth.steer == pytest.approx(
        math.radians(10), abs=0.01
    )
    assert "safety ok" in line and "speed set +1.00" in line
    truth, line = seen[4.9]
    assert "estop" in line and truth.speed < seen[3.9][0].speed - 0.05
    if category == 0:  # relays open at once: coasting down
        assert truth.speed > 0.3
    else:  # braked to a stop within the second, then the relays opened
        assert (
            abs(truth.speed) < 0.05 and res["faults"] and any("relays open" in c for _, _, c in res["faults"])
        )
    truth, line = seen[6.4]
    assert "safety ok" in line and "speed set +0.25" in line  # reset, then driving again
    assert any("estop" in c for _, _, c in res["faults"]) and any("reset" in c for _, _, c in res["faults"])


def test_cli_without_tty_fails_with_one_line():
    app = typer.Typer()

    class G:
        pass

    G.app = app
    teleop_cmd.register(G)

    @app.command("noop")
    def _noop():
        pass

    r = CliRunner().invoke(app, ["teleop"])
    assert isinstance(r.exception, ConfigError)
    msg = str(r.exception)
    assert "tty" in msg and "\n" not in msg
