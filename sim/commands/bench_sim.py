"""``spr bench sim``: physics throughput of the SPR on flat ground, the HAL + low-level loops' real-time
factor, the OpenGL renderer MuJoCo gets, and (with ``--sensors``) the sensor costs in the default
scenario's lot ('hard' appearance, which casts shadows): per camera RGB render with/without shadows, label image, depth, LiDAR and LRF scans
(``sim.bench.sensors.bench_sensors``), and the real-time factor with every default sensor at its rate
(a table, or one JSON object with ``--json``)."""

from __future__ import annotations

import os
import time

import typer

from sim.streams import emit_json, machine_readable


def physics_steps_per_s(physics_dt: float, steps: int) -> tuple[float, float]:
    """Raw ``mj_step`` throughput of the flat scene, robot driving in a circle (one thread):
    (steps per wall second, steps per CPU second of this thread — the fairer figure on a loaded machine)."""
    import mujoco

    from sim.world.robot_model import SCENE_XML_PATH

    m = mujoco.MjModel.from_xml_path(str(SCENE_XML_PATH))
    m.opt.timestep = physics_dt
    d = mujoco.MjData(m)
    d.ctrl[m.actuator("spr/drive").id] = 15.0
    d.ctrl[m.actuator("spr/steer_motor").id] = 0.3
    mujoco.mj_step(m, d, nstep=500)  # settle, warm caches
    t0, c0 = time.perf_counter(), time.thread_time()
    mujoco.mj_step(m, d, nstep=steps)
    return steps / (time.perf_counter() - t0), steps / (time.thread_time() - c0)


def backend_real_time_factor(physics_dt: float, sim_seconds: float) -> tuple[float, float]:
    """Sim seconds per wall second and per CPU second of :class:`SimRobot` + :class:`LowLevelController`
    (proprioceptive sensors only)."""
    import numpy as np

    from robot.config import RobotConfig
    from sim.backend import SimRobot
    from sim.world.robot_model import SCENE_XML_PATH

    cfg = RobotConfig()
    robot = SimRobot(SCENE_XML_PATH, cfg, np.random.default_rng(0), physics_dt=physics_dt)
    return _drive_timed(robot, cfg, sim_seconds, 1.0, 0.3, time.thread_time)


def _drive_timed(robot, cfg, sim_seconds: float, speed: float, steer: float, cpu_clock) -> tuple[float, float]:
    """Drive ``robot`` through the low-level loops for ``sim_seconds``; (sim s per wall s, per CPU s)."""
    from robot.lowlevel import LowLevelController

    ll = LowLevelController(cfg)
    t0, c0 = time.perf_counter(), cpu_clock()
    while robot.clock() < sim_seconds:
        robot.sleep_until(ll.next_update_time())
        robot.send(ll.update(robot.read(), speed, steer, robot.clock()))
    wall, cpu = time.perf_counter() - t0, cpu_clock() - c0
    robot.close()
    return sim_seconds / wall, sim_seconds / cpu


def default_world(overrides: dict | None = None):
    """(compiled model, robot config) of the default scenario (its lot, appearance and patrol cameras),
    with optional dotted ``overrides`` (e.g. ``{"appearance.preset": "hard"}``)."""
    from sim.commands.world import build_world
    from sim.scenario import load_scenario

    scenario = load_scenario(None, overrides or {})
    _, _, spec = build_world(scenario)
    return spec.compile(), scenario.robot


def sensor_timings(repeats: int) -> dict:
    """``bench_sensors`` on the default scenario's world with the 'hard' appearance (its lights cast
    shadows, so the with/without-shadow figures differ; the default appearance has none), robot at its
    start pose: keys ``sensors/...``."""
    import mujoco

    model, cfg = default_world({"appearance.preset": "hard"})
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return {f"sensors/{k}": (round(v, 3) if isinstance(v, float) else v)
            for k, v in bench_sensors_of(model, data, cfg, repeats).items()}


def bench_sensors_of(model, data, cfg, repeats: int) -> dict:
    from sim.bench.sensors import bench_sensors

    return bench_sensors(model, data, cfg, repeats=repeats)


def all_sensors_real_time_factor(sim_seconds: float) -> tuple[float, float]:
    """Sim seconds per wall second and per process-CPU second of :class:`SimRobot` with every default
    sensor of the default scenario at its rate (cameras, LiDAR, LRF, IMU, GNSS, encoders) plus the
    low-level loops, robot driving a slow circle in the lot, at ``spr run``'s physics step. The renderer
    may use more threads than one; the CPU figure counts them all."""
    import numpy as np

    from sim.backend import SimRobot
    from sim.runs.patrol import PHYSICS_DT as physics_dt
    from sim.sensors.factory import make_sensors

    model, cfg = default_world()
    rng = np.random.default_rng(0)
    robot = SimRobot(model, cfg, rng, physics_dt=physics_dt, sensors=make_sensors(model, cfg, rng))
    return _drive_timed(robot, cfg, sim_seconds, 0.8, 0.2, time.process_time)


def gl_renderer() -> str:
    """GL_RENDERER string of MuJoCo's offscreen context (MUJOCO_GL, default egl), or why there is none."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        import mujoco

        ctx = mujoco.GLContext(64, 64)
        ctx.make_current()
        try:
            from OpenGL import GL

            s = GL.glGetString(GL.GL_RENDERER)
            v = GL.glGetString(GL.GL_VERSION)
            return f"{s.decode()} | {v.decode()}" if s else "unknown (glGetString returned nothing)"
        finally:
            ctx.free()
    except Exception as err:  # report, do not fail the benchmark
        return f"unavailable ({type(err).__name__}: {err})"


def register(cli) -> None:
    @cli.bench.command("sim")
    @machine_readable()
    def bench_sim(
        as_json: bool = typer.Option(False, "--json", help="print one JSON object"),
        steps: int = typer.Option(50_000, "--steps", min=1000, help="physics steps to time"),
        physics_dt: float = typer.Option(0.002, "--physics-dt", help="physics step [s]"),
        sim_seconds: float = typer.Option(20.0, "--sim-seconds", help="sim time for the HAL + loops figure [s]"),
        sensors: bool = typer.Option(False, "--sensors/--no-sensors",
                                     help="also time the sensors in the default lot (about a minute)"),
        sensor_seconds: float = typer.Option(5.0, "--sensor-seconds", min=0.5,
                                             help="sim time with all sensors [s]"),
        repeats: int = typer.Option(10, "--repeats", min=1, help="repetitions per sensor timing"),
    ) -> None:
        """Physics steps/s on one core, real-time factors, GL renderer."""
        import mujoco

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
