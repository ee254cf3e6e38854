"""``spr calibrate sensors``: the twin's sensor noise fitted from a robot's log
(:mod:`sim.sensors.calibrate`): ``noise.toml`` (the twin's sensor sections, and the estimator's
calibration as comments) and ``calibration.json`` into ``--out``; the TOML on stdout, or one JSON object
with ``--json``."""

from __future__ import annotations

from pathlib import Path

import typer

from sim.streams import emit, emit_json, machine_readable


def register(cli) -> None:
    @cli.calibrate.command("sensors")
    @machine_readable()
    def sensors(
        config: Path = typer.Option(..., "--config", help="robot.toml with the log's topic map and mounts"),
        log: Path = typer.Option(..., "--log", help="the log (rosbag1 .bag, rosbag2 folder / MCAP)"),
        out: Path | None = typer.Option(None, "--out", help="folder for noise.toml and calibration.json"),
        min_still: float = typer.Option(
            2.0, "--min-still", min=0.1, help="seconds of standstill a still segment needs"
        ),
        as_json: bool = typer.Option(False, "--json", help="one JSON object on stdout"),
    ) -> None:
        """Fit gyro noise and bias walk (still segments), odometry scale and slip, GNSS noise, multipath and
        outages from a log, as the twin's robot.sensors sections."""
        import json

        from sim.runs.outputs import atomic_write_text, check_output_dir, output_dir
        from sim.sensors.calibrate import calibrate, noise_toml

        if out is not None:
            check_output_dir(out)
        fit = calibrate(config, log, min_still=min_still)
        text = noise_toml(fit)
        if out is not None:
            with output_dir(out) as tmp:
                atomic_write_text(tmp / "noise.toml", text)
                atomic_write_text(tmp / "calibration.json", json.dumps(fit, indent=2) + "\n")
        if as_json:
            emit_json(fit)
        else:
            emit(text)
