"""``spr drive``: drive the SPR on flat ground with constant (open-loop) speed and steering set-points,
through the low-level speed and steering loops on the HAL, and write the trajectory (csv + png)."""

from __future__ import annotations

import math
from pathlib import Path

import typer


def register(cli) -> None:
    @cli.app.command("drive")
    def drive(
        speed: float = typer.Option(1.0, "--speed", help="speed set-point [m/s]"),
        steer_deg: float = typer.Option(0.0, "--steer-deg", help="steering set-point [deg], left positive"),
        seconds: float = typer.Option(10.0, "--seconds", help="sim time to drive [s]"),
        out: Path = typer.Option(..., "--out", help="output folder (trajectory.csv, trajectory.png)"),
        config: Path = typer.Option(None, "--config", help="robot config TOML (robot.config.RobotConfig)"),
        seed: int = typer.Option(0, "--seed", help="sensor-noise seed"),
        physics_dt: float = typer.Option(0.002, "--physics-dt", help="physics step [s]"),
        quiet: bool = typer.Option(False, "--quiet", help="no progress output"),
    ) -> None:
        """Drive open loop (constant set-points, closed low-level loops) on flat ground; write the
        trajectory."""
        from robot.config import ConfigError, RobotConfig, dump_toml, load_toml
        from sim.progress import Progress
        from sim.runs.drive import run_drive, write_csv, write_png
        from sim.runs.outputs import atomic_write_text, check_output_dir, output_dir

        cfg = load_toml(RobotConfig, config) if config else RobotConfig()
        if not (seconds > 0 and math.isfinite(seconds)):
            raise ConfigError(f"--seconds {seconds}: must be positive")
        if abs(speed) > cfg.control.max_speed:
            raise ConfigError(f"--speed {speed}: beyond control.max_speed {cfg.control.max_speed} m/s")
        if abs(steer_deg) > cfg.geometry.max_steer_deg:
            raise ConfigError(
                f"--steer-deg {steer_deg}: beyond geometry.max_steer_deg {cfg.geometry.max_steer_deg}"
            )
        check_output_dir(out)
        with Progress("spr drive:", quiet=quiet) as prog:
            rows = run_drive(
                cfg,
                speed,
                math.radians(steer_deg),
                seconds,
                seed,
                physics_dt,
                progress=lambda t: prog.update(t / seconds, sim_time=t),
            )
        with output_dir(out) as tmp:
            write_csv(tmp / "trajectory.csv", rows)
            write_png(
                tmp / "trajectory.png",
                rows,
                f"spr drive --speed {speed} --steer-deg {steer_deg} --seconds {seconds}",
            )
            atomic_write_text(tmp / "config.resolved.toml", dump_toml(cfg))
        last = rows[-1]
        typer.echo(
            f"drove {seconds:g} s: end x={last[1]:.3f} m y={last[2]:.3f} m "
            f"yaw={math.degrees(last[3]):.1f} deg "
            f"speed={last[4]:.3f} m/s -> {out}/trajectory.csv, trajectory.png"
        )
