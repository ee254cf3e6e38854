"""``spr teleop``: drive the sim from the terminal keyboard through the same low-level loops and safety
layer the robot runs (raw tty, non-blocking reads), showing speed, steering and safety state."""

from __future__ import annotations

import math
import os
import sys

import typer


def register(cli) -> None:
    @cli.app.command("teleop")
    def teleop_cmd(
        seed: int = typer.Option(0, help="seed of the sensor noise (and of the lot with --lot)"),
        lot: bool = typer.Option(
            False, "--lot", help="drive in a small generated lot instead of the flat scene"
        ),
        duration: float = typer.Option(0.0, min=0.0, help="[s] sim time limit (0 = until q)"),
        estop_category: int = typer.Option(
            0, min=0, max=1, help="e-stop stop category: 0 opens the relays at once, 1 brakes to a stop first"
        ),
    ) -> None:
        """Drive the simulated SPR from the keyboard: w/s speed, a/d steer, space stop, e e-stop, r reset,
        q quit."""
        from robot.config import ConfigError
        from robot.teleop import drive_session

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
        cfg = cfg.model_copy(
            update={
                "sensors": s.model_copy(
                    update={"cameras": (), "lrf": s.lrf.model_copy(update={"enabled": False})}
                )
            }
        )
        if lot:
            from sim.world.appearance import AppearanceConfig, resolve_appearance
            from sim.world.lot import LotConfig, generate_lot
            from sim.world.mjcf import world_spec

            the_lot = generate_lot(LotConfig(), np.random.default_rng(seed))
            app = resolve_appearance(AppearanceConfig(), the_lot, np.random.default_rng(seed))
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
            from robot.safety import SafetyConfig

            result = drive_session(
                robot,
                cfg,
                read_keys,
                show,
                t_max=duration or math.inf,
                safety_params=SafetyConfig(estop_category=estop_category),
            )
        finally:
            termios.tcsetattr(fd, termios.TCSADRAIN, saved)
            robot.close()
            sys.stdout.write("\n")
        for stamp, source, cause in result["faults"]:
            typer.echo(f"{stamp:8.2f} s  {source}: {cause}")
