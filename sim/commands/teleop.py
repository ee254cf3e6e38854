"""``spr teleop``: drive the sim from the terminal keyboard through the same low-level loops and safety
layer the robot runs (raw tty, non-blocking reads), showing speed, steering and safety state."""

from __future__ import annotations

import math
import os
import sys
import time
from typing import Callable

import typer

STATUS_PERIOD = 0.1  # [s] wall time between status-line refreshes
KEY_PERIOD = 0.02  # [s] sim time between keyboard polls / set-points (50 Hz)


def status_line(now: float, speed_sp: float, speed: float | None, steer_sp: float, steer: float | None,
                safety: str) -> str:
    v = f"{speed:+.2f}" if speed is not None else "  n/a"
    d = f"{math.degrees(steer):+5.1f}" if steer is not None else "  n/a"
    return (f"t {now:7.2f} s | speed set {speed_sp:+.2f} meas {v} m/s | steer set {math.degrees(steer_sp):+5.1f} "
            f"meas {d} deg | safety {safety}")


def drive_session(robot, cfg, read_keys: Callable[[], bytes], show: Callable[[str], None],
                  t_max: float = math.inf, realtime: bool = True, clock: Callable[[], float] = time.monotonic,
                  safety_params=None) -> dict:
    """The teleop loop on any :class:`robot.hal.Robot`: keys → :class:`robot.teleop.Teleop` set-points →
    :class:`robot.safety.SafetyLayer` → :class:`robot.lowlevel.LowLevelController` → ``robot.send``.
    ``read_keys`` returns the raw bytes typed since the last call (b"" if none). With ``realtime`` the sim
    is paced to wall time. ``safety_params``: a :class:`robot.safety.SafetyParams` (default: the defaults).
    Returns the final teleop state, safety state and fault log."""
    from robot.hal import ActuatorCommand
    from robot.lowlevel import LowLevelController
    from robot.safety import SafetyLayer, SafetyParams
    from robot.teleop import Teleop, TeleopConfig, decode_keys

    tele = Teleop(TeleopConfig(max_speed=cfg.control.max_speed, max_steer=cfg.geometry.max_steer))
    safety = SafetyLayer(cfg, safety_params or SafetyParams())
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
            show(status_line(now, tele.state.speed, ll.speed, tele.state.steer, ll.steering, safe.state.summary()))
            last_show = wall
        now = min(ll.next_update_time(), next_key)
        if realtime:
            lag = (now - t0_sim) - (clock() - t0_wall)
            if lag > 0:
                time.sleep(lag)
        robot.sleep_until(now)
    robot.send(ActuatorCommand.stop(robot.clock()))  # leave the robot braked
    return {"teleop": tele.state, "safety": safety.state, "faults": list(safety.log.entries)}


def register(cli) -> None:
    @cli.app.command("teleop")
    def teleop_cmd(
        seed: int = typer.Option(0, help="seed of the sensor noise (and of the lot with --lot)"),
        lot: bool = typer.Option(False, "--lot", help="drive in a small generated lot instead of the flat scene"),
        duration: float = typer.Option(0.0, min=0.0, help="[s] sim time limit (0 = until q)"),
        estop_category: int = typer.Option(
            0, min=0, max=1, help="e-stop stop category: 0 opens the relays at once, 1 brakes to a stop first"),
    ) -> None:
        """Drive the simulated SPR from the keyboard: w/s speed, a/d steer, space stop, e e-stop, r reset, q quit."""
        from robot.config import ConfigError

        if not (sys.stdin.isatty() and sys.stdout.isatty()):
            raise ConfigError("teleop: needs an interactive terminal (stdin/stdout is not a tty)")
        import select
        import termios
        import tty

        import numpy as np

        from robot.config import RobotConfig
        from robot.teleop import HELP
        from sim.backend import SimRobot

        cfg = RobotConfig()
        # teleop needs the encoders and the LiDAR (obstacle stop); no cameras or LRF
        s = cfg.sensors
        cfg = cfg.model_copy(update={"sensors": s.model_copy(update={
            "cameras": (), "lrf": s.lrf.model_copy(update={"enabled": False})})})
        if lot:
            from sim.world.appearance import AppearanceParams, resolve_appearance
            from sim.world.lot import LotParams, generate_lot
            from sim.world.mjcf import world_spec

            the_lot = generate_lot(LotParams(), np.random.default_rng(seed))
            app = resolve_appearance(AppearanceParams(), the_lot, np.random.default_rng(seed))
            model = world_spec(the_lot, app, cfg).compile()
        else:
            from sim.world.robot_model import flat_scene_spec

            model = flat_scene_spec(cfg).compile()
        from sim.sensors.factory import make_sensors

        rng = np.random.default_rng(seed)
        robot = SimRobot(model, cfg, rng, sensors=make_sensors(model, cfg, rng.spawn(1)[0]))
        fd = sys.stdin.fileno()
        saved = termios.tcgetattr(fd)

        def read_keys() -> bytes:
            data = b""
            while select.select([fd], [], [], 0)[0]:
                chunk = os.read(fd, 64)
                if not chunk:
                    break
                data += chunk
            return data

        def show(line: str) -> None:
            sys.stdout.write("\r\x1b[2K" + line)
            sys.stdout.flush()

        sys.stdout.write(HELP + "\r\n")
        try:
            tty.setcbreak(fd, termios.TCSANOW)  # keep keys typed during start-up
            from robot.safety import SafetyParams

            result = drive_session(robot, cfg, read_keys, show, t_max=duration or math.inf,
                                   safety_params=SafetyParams(estop_category=estop_category))
        finally:
            termios.tcsetattr(fd, termios.TCSADRAIN, saved)
            robot.close()
            sys.stdout.write("\n")
        for stamp, source, cause in result["faults"]:
            typer.echo(f"{stamp:8.2f} s  {source}: {cause}")
