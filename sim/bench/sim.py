"""Physics throughput of the SPR on flat ground, the HAL + low-level loops' real-time factor, the OpenGL
renderer MuJoCo gets, and the sensor costs in the default scenario's lot (``spr bench sim``)."""

from __future__ import annotations

import os
import time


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


def _drive_timed(
    robot, cfg, sim_seconds: float, speed: float, steer: float, cpu_clock
) -> tuple[float, float]:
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
    from sim.scenario import load_scenario
    from sim.world.build import build_world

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
    return {
        f"sensors/{k}": (round(v, 3) if isinstance(v, float) else v)
        for k, v in bench_sensors_of(model, data, cfg, repeats).items()
    }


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
    from sim.sensors.factory import make_sensors
    from sim.timing import PATROL_PHYSICS_DT as physics_dt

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
