"""``spr bench sim``: physics throughput of the SPR on flat ground, the HAL + low-level loops' real-time
factor, the OpenGL renderer MuJoCo gets, and (with ``--sensors``) the sensor costs in the default scenario's
lot ('hard' appearance, which casts shadows): per camera RGB render with/without shadows, label image, depth,
LiDAR and LRF scans (``sim.bench.sensors.bench_sensors``), and the real-time factor with every default sensor
at its rate (a table, or one JSON object with ``--json``)."""

from __future__ import annotations

import os

import typer

from sim.streams import emit_json, machine_readable


def register(cli) -> None:
    @cli.bench.command("sim")
    @machine_readable()
    def bench_sim(
        as_json: bool = typer.Option(False, "--json", help="print one JSON object"),
        steps: int = typer.Option(50_000, "--steps", min=1000, help="physics steps to time"),
        physics_dt: float = typer.Option(0.002, "--physics-dt", help="physics step [s]"),
        sim_seconds: float = typer.Option(
            20.0, "--sim-seconds", help="sim time for the HAL + loops figure [s]"
        ),
        sensors: bool = typer.Option(
            False, "--sensors/--no-sensors", help="also time the sensors in the default lot (about a minute)"
        ),
        sensor_seconds: float = typer.Option(
            5.0, "--sensor-seconds", min=0.5, help="sim time with all sensors [s]"
        ),
        repeats: int = typer.Option(10, "--repeats", min=1, help="repetitions per sensor timing"),
    ) -> None:
        """Physics steps/s on one core, real-time factors, GL renderer."""
        import mujoco

        from sim.bench.sim import (
            all_sensors_real_time_factor,
            backend_real_time_factor,
            gl_renderer,
            physics_steps_per_s,
            sensor_timings,
        )

        sps, sps_cpu = physics_steps_per_s(physics_dt, steps)
        rtf, rtf_cpu = backend_real_time_factor(physics_dt, sim_seconds)
        result = {
            "mujoco": mujoco.__version__,
            "physics_dt_s": physics_dt,
            "physics_steps_per_s": round(sps, 1),
            "physics_steps_per_cpu_s": round(sps_cpu, 1),
            "physics_real_time_factor": round(sps * physics_dt, 2),
            "hal_loops_real_time_factor": round(rtf, 2),
            "hal_loops_real_time_factor_cpu": round(rtf_cpu, 2),
            "gl_renderer": gl_renderer(),
            "mujoco_gl": os.environ.get("MUJOCO_GL", ""),
        }
        if sensors:
            import cv2

            cv2.setNumThreads(1)
            result.update(sensor_timings(repeats))
            rtf_s, rtf_s_cpu = all_sensors_real_time_factor(sensor_seconds)
            result["all_sensors_real_time_factor"] = round(rtf_s, 3)
            result["all_sensors_real_time_factor_cpu"] = round(rtf_s_cpu, 3)
        if as_json:
            emit_json(result)
            return
        from rich.console import Console
        from rich.table import Table

        table = Table(title="spr bench sim (SPR on flat ground, one thread)")
        table.add_column("figure", no_wrap=True)
        table.add_column("value", justify="right")
        for k, v in result.items():
            table.add_row(k, str(v))
        Console().print(table)
