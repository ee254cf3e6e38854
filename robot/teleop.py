"""Keyboard teleoperation as a pure state machine: key names in, speed/steer set-points out.

The terminal front end (``spr teleop``) reads raw bytes, :func:`decode_keys` turns them into key names,
:meth:`Teleop.handle` updates the set-points. Set-points are sticky (they hold until changed); the
caller forwards them to the safety layer every tick, so the command watchdog still trips if the loop dies.

Keys: w/↑ faster, s/↓ slower (then reverse), a/← steer left, d/→ steer right, c centre the steering,
space stop (speed 0), e e-stop, r reset the safety latches, q / Ctrl-C quit.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

__all__ = ["HELP", "Teleop", "TeleopConfig", "TeleopState", "decode_keys"]

HELP = "w/s or ↑/↓ speed, a/d or ←/→ steer, c centre, space stop, e e-stop, r reset, q quit"

_ESCAPES = {
    b"\x1b[A": "up",
    b"\x1b[B": "down",
    b"\x1b[C": "right",
    b"\x1b[D": "left",
    b"\x1bOA": "up",
    b"\x1bOB": "down",
    b"\x1bOC": "right",
    b"\x1bOD": "left",
}
_KEYS = {
    "w": "up",
    "s": "down",
    "a": "left",
    "d": "right",
    "c": "centre",
    " ": "stop",
    "e": "estop",
    "r": "reset",
    "q": "quit",
    "\x03": "quit",
    "\x04": "quit",
}


def decode_keys(data: bytes) -> list[str]:
    """Key names in a chunk of raw terminal input (arrow escape sequences and letters; others dropped)."""
    out: list[str] = []
    i = 0
    while i < len(data):
        seq = data[i : i + 3]
        if seq in _ESCAPES:
            out.append(_ESCAPES[seq])
            i += 3
            continue
        ch = chr(data[i]).lower() if data[i] < 128 else ""
        if ch in _KEYS:
            out.append(_KEYS[ch])
        i += 1
    return out


@dataclass(frozen=True)
class TeleopConfig:
    """speed_step [m/s] per key, steer_step [rad] per key, max_speed / max_reverse [m/s], max_steer [rad]."""

    speed_step: float = 0.25
    steer_step: float = math.radians(5.0)
    max_speed: float = 2.0
    max_reverse: float = 0.5
    max_steer: float = math.radians(35.0)


@dataclass(frozen=True)
class TeleopState:
    """Set-points speed [m/s], steer [rad]; one-shot requests estop/reset (cleared by the next key); quit."""

    speed: float = 0.0
    steer: float = 0.0
    estop: bool = False
    reset: bool = False
    quit: bool = False


class Teleop:
    def __init__(self, cfg: TeleopConfig = TeleopConfig()):
        self.cfg = cfg
        self.state = TeleopState()

    def handle(self, key: str) -> TeleopState:
        """Apply one key name (see :func:`decode_keys`); unknown keys change nothing."""
        c, s = self.cfg, replace(self.state, estop=False, reset=False)
        clamp_v = lambda v: round(min(c.max_speed, max(-c.max_reverse, v)), 9)  # noqa: E731
        clamp_d = lambda d: min(c.max_steer, max(-c.max_steer, d))  # noqa: E731
        if key == "up":
            s = replace(s, speed=clamp_v(s.speed + c.speed_step))
        elif key == "down":
            s = replace(s, speed=clamp_v(s.speed - c.speed_step))
        elif key == "left":
            s = replace(s, steer=clamp_d(s.steer + c.steer_step))
        elif key == "right":
            s = replace(s, steer=clamp_d(s.steer - c.steer_step))
        elif key == "centre":
            s = replace(s, steer=0.0)
        elif key == "stop":
            s = replace(s, speed=0.0)
        elif key == "estop":
            s = replace(s, speed=0.0, estop=True)
        elif key == "reset":
            s = replace(s, speed=0.0, reset=True)
        elif key == "quit":
            s = replace(s, speed=0.0, quit=True)
        self.state = s
        return s

    def handle_all(self, keys: list[str]) -> TeleopState:
        """Apply several keys; a one-shot request among them stays set in the result."""
        est = rst = False
        for k in keys:
            st = self.handle(k)
            est, rst = est or st.estop, rst or st.reset
        self.state = replace(self.state, estop=est, reset=rst)
        return self.state


STATUS_PERIOD = 0.1  # [s] wall time between status-line refreshes


KEY_PERIOD = 0.02  # [s] sim time between keyboard polls / set-points (50 Hz)


def status_line(
    now: float, speed_sp: float, speed: float | None, steer_sp: float, steer: float | None, safety: str
) -> str:
    v = f"{speed:+.2f}" if speed is not None else "  n/a"
    d = f"{math.degrees(steer):+5.1f}" if steer is not None else "  n/a"
    return (
        f"t {now:7.2f} s | speed set {speed_sp:+.2f} meas {v} m/s | steer set {math.degrees(steer_sp):+5.1f} "
        f"meas {d} deg | safety {safety}"
    )


def drive_session(
    robot,
    cfg,
    read_keys: Callable[[], bytes],
    show: Callable[[str], None],
    t_max: float = math.inf,
    realtime: bool = True,
    clock: Callable[[], float] = time.monotonic,
    safety_params=None,
) -> dict:
    """The teleop loop on any :class:`robot.hal.Robot`: keys → :class:`robot.teleop.Teleop` set-points →
    :class:`robot.safety.SafetyLayer` → :class:`robot.lowlevel.LowLevelController` → ``robot.send``.
    ``read_keys`` returns the raw bytes typed since the last call (b"" if none). With ``realtime`` the sim
    is paced to wall time. ``safety_params``: a :class:`robot.safety.SafetyConfig` (default: the defaults).
    Returns the final teleop state, safety state and fault log."""
    from robot.hal import ActuatorCommand
    from robot.lowlevel import LowLevelController
    from robot.safety import SafetyConfig, SafetyLayer
    from robot.teleop import Teleop, TeleopConfig, decode_keys

    tele = Teleop(TeleopConfig(max_speed=cfg.control.max_speed, max_steer=cfg.geometry.max_steer))
    safety = SafetyLayer(cfg, safety_params or SafetyConfig())
    ll = LowLevelController(cfg)
    t0_sim, t0_wall = robot.clock(), clock()
    now = next_key = robot.clock()
    last_show = -math.inf
    while now - t0_sim < t_max:
        frame = robot.read()
        if now >= next_key - 1e-9:
            st = tele.handle_all(decode_keys(read_keys()))
            if st.quit:
                break
            if st.estop:
                safety.estop(now, "teleop key")
            if st.reset:
                safety.reset(now)
            safety.setpoint(st.speed, st.steer, now)
            next_key += KEY_PERIOD
        safe = safety.update(frame, now)
        robot.send(safety.filter(ll.update(frame, safe.speed, safe.steer, now)))
        wall = clock()
        if wall - last_show >= STATUS_PERIOD:
            show(
                status_line(
                    now, tele.state.speed, ll.speed, tele.state.steer, ll.steering, safe.state.summary()
                )
            )
            last_show = wall
        now = min(ll.next_update_time(), next_key)
        if realtime:
            lag = (now - t0_sim) - (clock() - t0_wall)
            if lag > 0:
                time.sleep(lag)
        robot.sleep_until(now)
    robot.send(ActuatorCommand.stop(robot.clock()))  # leave the robot braked
    return {"teleop": tele.state, "safety": safety.state, "faults": list(safety.log.entries)}
