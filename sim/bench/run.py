"""Closed-loop real-time factor of a patrol with the share of time per component (``spr bench run``)."""

from __future__ import annotations

import time


def bench_patrol(scenario_name: str | None, seconds: float, segmenter: str | None) -> dict:
    from sim.runs.patrol import simulate
    from sim.scenario import load_scenario, resolve_path, scenario_overrides

    overrides = {**scenario_overrides(segmenter=segmenter), "duration_s": seconds}
    sc = load_scenario(resolve_path(scenario_name) if scenario_name else None, overrides)
    c0 = time.process_time()
    res = simulate(sc)
    cpu = time.process_time() - c0
    timing = {k: v for k, v in res.timing.items() if "." not in k}
    total = sum(timing.values())
    return {
        "scenario": sc.name,
        "segmenter": sc.stack.perception.segmenter,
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
