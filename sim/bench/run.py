"""Closed-loop real-time factor of a patrol with the share of time per component, against the loop's own
bound (``spr bench run``).

The bound is what one simulated second must cost whatever the stack does around it: the scenario's
physics steps, each camera's render pass, read-back and noise models at its rate, each segmentation of a
frame perception consumes, and each LiDAR and LRF cast. :func:`bound_parts` times every part alone on
the scenario's world with the robot at its start pose; their sum per simulated second gives the bound
real-time factor, and the closed loop's real-time factor divided by it the share of the bound the loop
reaches.
"""

from __future__ import annotations

import time
from functools import partial

PHYSICS_CHUNK = 100
"""physics steps timed in one call by :func:`bound_parts`"""


def bound_parts(scenario, repeats: int = 10) -> dict[str, dict[str, float]]:
    """Each part of one simulated second of ``scenario`` timed alone: part name → ``per_call_ms`` and
    ``per_call_cpu_ms`` (median wall and process-CPU time of one call [ms]), ``calls_per_s`` (calls in
    one simulated second) and ``ms_per_sim_s`` (their product, wall).

    Parts: ``physics`` (one ``mj_step``, the robot driving off its start pose), per enabled camera
    ``camera/<name>/render`` (scene update and render pass), ``camera/<name>/read-back`` (the pixels
    and their conversion) and ``camera/<name>/noise`` (photometric and depth noise), per camera the
    stack segments ``segment/<name>`` (at most the perception rate), ``lidar/cast`` and ``lrf/cast``.
    A multisampled camera renders colour and depth in two passes, timed together under ``render``.
    """
    import mujoco
    import numpy as np

    from robot.stack import Stack
    from sim.backend import SimRobot
    from sim.bench.sensors import median_ms
    from sim.sensors.camera import CameraSensor
    from sim.sensors.factory import make_sensors
    from sim.timing import PATROL_PHYSICS_DT
    from sim.world.build import build_world

    cfg = scenario.robot
    lot, _appearance, spec = build_world(scenario)
    model = spec.compile()
    sensors = make_sensors(model, cfg, np.random.default_rng(0))
    robot = SimRobot(model, cfg, np.random.default_rng(1), physics_dt=PATROL_PHYSICS_DT, sensors=sensors)
    origin = (scenario.origin.lat, scenario.origin.lon)
    stack = Stack(cfg, scenario.stack, lot.route, origin, lot.start)
    try:
        robot.set_pose(lot.start)
        data = robot.data
        mujoco.mj_forward(model, data)
        out: dict[str, dict[str, float]] = {}

        def put(key: str, fn, calls_per_s: float, n: int = repeats, per_call: int = 1, setup=None) -> None:
            wall, cpu = median_ms(fn, n, setup)
            out[key] = {
                "per_call_ms": wall / per_call,
                "per_call_cpu_ms": cpu / per_call,
                "calls_per_s": float(calls_per_s),
                "ms_per_sim_s": wall / per_call * calls_per_s,
            }

        moving = mujoco.MjData(model)
        mujoco.mj_copyData(moving, model, data)
        moving.ctrl[model.actuator("spr/drive").id] = 0.2 * cfg.drive.max_current_a
        put(
            "physics",
            partial(mujoco.mj_step, model, moving, nstep=PHYSICS_CHUNK),
            1.0 / PATROL_PHYSICS_DT,
            n=max(3, repeats // 2),
            per_call=PHYSICS_CHUNK,
        )
        p = scenario.stack.perception
        segmented = () if stack.laser_only else p.cameras
        for s in sensors:
            if isinstance(s, CameraSensor):
                key, rate = f"camera/{s.name}", s.cfg.rate_hz
                if s.one_pass:  # each pass read back before the next one: nothing left queued
                    put(f"{key}/render", partial(s.render_pass, data), rate, setup=s.read_back)
                    put(f"{key}/read-back", s.read_back, rate, setup=partial(s.render_pass, data))
                    rgb, depth = s.read_back()
                else:
                    render = s.render_rgbd if s.cfg.depth else s.render_rgb
                    put(f"{key}/render", partial(render, data), rate)
                    img = render(data)
                    rgb, depth = img if s.cfg.depth else (img, None)
                put(
                    f"{key}/noise",
                    lambda s=s, rgb=rgb, depth=depth: (
                        s._apply_photometric(rgb),
                        s.depth_noise(depth) if depth is not None else None,
                    ),
                    rate,
                )
                if s.name in segmented:
                    segmenter = stack.pipelines[s.name].segmenter
                    put(f"segment/{s.name}", partial(segmenter.segment, rgb), min(rate, p.rate_hz))
            else:
                put(f"{s.name}/cast", partial(s.sample, model, data, 0.0), 1.0 / s.period, n=max(repeats, 50))
        return out
    finally:
        robot.close()


def bound_summary(parts: dict[str, dict[str, float]], rtf_wall: float, rtf_cpu: float | None = None) -> dict:
    """The bound of a simulated second from :func:`bound_parts`: ``ms_per_sim_s`` (the parts' sum, wall),
    ``real_time_factor`` (1000 / that) and ``share_reached`` (the loop's ``rtf_wall`` over it); the same
    from the parts' process-CPU times under ``..._cpu``, against the loop's ``rtf_cpu`` (the fairer pair
    on a machine other work shares)."""

    def bound(total: float, rtf_loop: float | None) -> tuple[float | None, float | None]:
        rtf = 1000.0 / total if total > 0 else None
        return rtf, (rtf_loop / rtf if rtf and rtf_loop is not None else None)

    total = sum(v["ms_per_sim_s"] for v in parts.values())
    total_cpu = sum(v["per_call_cpu_ms"] * v["calls_per_s"] for v in parts.values())
    rtf, share = bound(total, rtf_wall)
    rtf_c, share_c = bound(total_cpu, rtf_cpu)
    return {
        "parts": parts,
        "ms_per_sim_s": total,
        "real_time_factor": rtf,
        "share_reached": share,
        "ms_per_sim_s_cpu": total_cpu,
        "real_time_factor_cpu": rtf_c,
        "share_reached_cpu": share_c,
    }


def bench_patrol(
    scenario_name: str | None, seconds: float, segmenter: str | None, pipelined: bool = False
) -> dict:
    """The closed loop's time per component over ``seconds`` of patrol, and the bound of its parts timed
    alone (:func:`bound_parts`, under ``bound``)."""
    from sim.runs.patrol import simulate
    from sim.scenario import load_scenario, resolve_path, scenario_overrides

    overrides = {**scenario_overrides(segmenter=segmenter, pipelined=pipelined), "duration_s": seconds}
    sc = load_scenario(resolve_path(scenario_name) if scenario_name else None, overrides)
    c0 = time.process_time()
    res = simulate(sc)
    cpu = time.process_time() - c0
    timing = {k: v for k, v in res.timing.items() if "." not in k}
    total = sum(timing.values())
    out = {
        "scenario": sc.name,
        "segmenter": sc.stack.perception.segmenter,
        "perception_workers": sc.stack.perception.workers,
        "sim_seconds": res.sim_time,
        "wall_seconds": res.wall_time,
        "cpu_seconds": cpu,
        "real_time_factor_wall": res.real_time_factor,
        "real_time_factor_cpu": res.sim_time / cpu if cpu > 0 else None,
        "share": {k: v / total for k, v in sorted(timing.items(), key=lambda kv: -kv[1])},
        "seconds": timing,
        "perception_stages_s": {k: v for k, v in res.timing.items() if k.startswith("perception.")},
        "perception_frames": res.stack.perception_frames,
    }
    out["bound"] = bound_summary(bound_parts(sc), res.real_time_factor, out["real_time_factor_cpu"])
    return out
