"""``spr bench sweep``: how the sweep backends scale on this machine.

One benchmark sweep (``runs`` runs of a cheap job on the tiny scenario's robot, each a distinct
``patrol.speed``) is run with the local backend at 1 and at 2 workers and with Ray at 2 workers, each
into a fresh folder. Throughput is measured from the first dispatch to the last result after every
worker has warmed up (``warm_all``), so pool start-up (tens of seconds of imports on a loaded machine,
paid once per worker) is reported separately and not mixed into the steady-state figures.

Figures: speedup(2) = T(1 worker) / T(2 workers), scaling efficiency = speedup(2) / 2; Ray throughput
relative to local (runs/s at 2 workers); per-run overhead outside the run = (dispatch-to-result time −
time inside the job) / dispatch-to-result time, summed over runs; start-up = end-to-end wall − busy wall.
The mean CPU time per run at 1 and 2 workers tells the sweep machinery's cost apart from CPU contention:
on a machine shared with other work, two runs at once may get less than two cores, which shows as a
longer wall time per run at the same CPU time.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

from sim.sweep.runner import run_sweep
from sim.sweep.spec import sweep_from_dict

TARGETS = {"efficiency_2": 0.8, "ray_vs_local": 0.9, "overhead": 0.02}


def bench_sweep_file(runs: int, job: str, seconds: float) -> dict:
    options = {"seconds": seconds} if job == "drive" else {"loop": "speed", "short": True} if job == "tune" else {"keep_outputs": False}
    speeds = [round(0.5 + 0.05 * i, 3) for i in range(runs)]
    return {"name": f"bench_{job}", "job": job, "job_options": options, "base": {"path": "tiny"},
            "time_limit_s": 3600.0, "axes": [{"path": "patrol.speed", "values": speeds}]}


def _measure(sweep, backend: str, workers: int) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix=f"spr-bench-sweep-{backend}{workers}-"))
    try:
        o = run_sweep(sweep, tmp, backend=backend, workers=workers, warm_all=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if o.failed:
        raise RuntimeError(f"bench sweep: {len(o.failed)} runs failed on {backend} with {workers} workers")
    n = len(o.executed)
    return {"backend": backend, "workers": workers, "runs": n, "busy_wall_s": o.busy_wall_s, "wall_s": o.wall_s,
            "startup_s": o.wall_s - o.busy_wall_s, "throughput_runs_per_s": n / o.busy_wall_s,
            "run_s": o.run_s, "slot_s": o.slot_s, "overhead": (o.slot_s - o.run_s) / o.slot_s,
            "mean_run_s": o.run_s / n, "mean_cpu_s": o.cpu_s / n}


def bench_sweep(runs: int = 6, job: str = "drive", seconds: float = 15.0, with_ray: bool = True) -> dict:
    sweep = sweep_from_dict(bench_sweep_file(runs, job, seconds), "<bench sweep>")
    local1 = _measure(sweep, "local", 1)
    local2 = _measure(sweep, "local", 2)
    speedup = local1["busy_wall_s"] / local2["busy_wall_s"]
    res = {"runs": runs, "job": job, "seconds": seconds, "local_1": local1, "local_2": local2,
           "speedup_2": speedup, "efficiency_2": speedup / 2.0,
           "overhead": max(local1["overhead"], local2["overhead"]), "targets": TARGETS}
    ray = None
    if with_ray:
        try:
            import ray as _ray  # noqa: F401
        except ImportError:
            res["ray_2"] = None
            res["ray_skipped"] = 'ray not installed (pip install "spr-twin[cluster]")'
        else:
            ray = _measure(sweep, "ray", 2)
            res["ray_2"] = ray
            res["ray_vs_local"] = ray["throughput_runs_per_s"] / local2["throughput_runs_per_s"]
            res["overhead"] = max(res["overhead"], ray["overhead"])
    rows = [
        ("mean CPU time per run, local 1 / 2 workers [s]", f"{local1['mean_cpu_s']:.2f} / {local2['mean_cpu_s']:.2f}", ""),
        ("mean wall time per run, local 1 / 2 workers [s]", f"{local1['mean_run_s']:.2f} / {local2['mean_run_s']:.2f}", ""),
        ("local, 1 worker: busy wall [s] (start-up [s])", f"{local1['busy_wall_s']:.1f} ({local1['startup_s']:.1f})", ""),
        ("local, 2 workers: busy wall [s] (start-up [s])", f"{local2['busy_wall_s']:.1f} ({local2['startup_s']:.1f})", ""),
        ("speedup(2)", f"{speedup:.2f}", ""),
        ("scaling efficiency speedup(2)/2", f"{speedup / 2:.2f}", f">= {TARGETS['efficiency_2']}"),
        ("per-run overhead outside the run, local 1 / 2", f"{local1['overhead']:.2%} / {local2['overhead']:.2%}",
         f"<= {TARGETS['overhead']:.0%}"),
    ]
    if ray is not None:
        rows += [
            ("Ray, 2 workers: busy wall [s] (start-up [s])", f"{ray['busy_wall_s']:.1f} ({ray['startup_s']:.1f})", ""),
            ("Ray throughput / local throughput (2 workers)", f"{res['ray_vs_local']:.2f}", f">= {TARGETS['ray_vs_local']}"),
            ("per-run overhead outside the run, Ray", f"{ray['overhead']:.2%}", f"<= {TARGETS['overhead']:.0%}"),
        ]
    res["table"] = rows
    return res
