import math

import pytest

from robot.teleop import Teleop, TeleopConfig, decode_keys


def test_decode_arrows_letters_and_junk():
    assert decode_keys(b"\x1b[A\x1b[Bw\x1b[C\x1b[Dx q\x03") == [
        "up",
        "down",
        "up",
        "right",
        "left",
        "stop",
        "quit",
        "quit",
    ]
    assert decode_keys(b"W\xff") == ["up"]
    assert decode_keys(b"") == []


def test_speed_and_steer_steps_and_limits():
    t = Teleop(TeleopConfig(speed_step=0.5, steer_step=math.radians(10), max_speed=1.5, max_reverse=0.5))
    for _ in range(5):
        st = t.handle("up")
    assert st.speed == 1.5
    for _ in range(10):
        st = t.handle("down")
    assert st.speed == -0.5
    for _ in range(10):
        st = t.handle("left")
    assert st.steer == pytest.approx(math.radians(35))
    st = t.handle("right")
    assert st.steer == pytest.approx(math.radians(25))
    assert t.handle("centre").steer == 0.0
    t.handle("up")
    assert t.handle("stop").speed == 0.0


def test_one_shot_requests_and_quit():
    t = Teleop()
    t.handle("up")
    st = t.handle("estop")
    assert st.estop and st.speed == 0.0
    assert not t.handle("left").estop  # one-shot
    assert t.handle_all(["reset", "up"]).reset
    assert t.state.speed == pytest.approx(0.25)
    assert t.handle("quit").quit and t.state.speed == 0.0
    assert t.handle("nonsense") == t.state
