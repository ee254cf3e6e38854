"""``spr bench sweep``: how the sweep backends scale on this machine.

One benchmark sweep (``runs`` runs of a cheap job on the tiny scenario's robot, each a distinct cruise
speed ``stack.patrol.follower.v_max``) is run with the local backend at 1 and at 2 workers and with Ray
at 2 workers, each into a fresh folder. Throughput is measured from the first dispatch to the last
result after every worker has warmed up (``warm_all``), so pool start-up (tens of seconds of imports on
a loaded machine, paid once per worker) is reported separately and not mixed into the steady-state
figures.

Figures: speedup(2) = T(1 worker) / T(2 workers), scaling efficiency = speedup(2) / 2; Ray throughput
relative to local (runs/s at 2 workers); per-run overhead outside the run = (dispatch-to-result time −
time inside the job) / dispatch-to-result time, summed over runs; start-up = end-to-end wall − busy wall.
The mean CPU time per run at 1 and 2 workers tells the sweep machinery's cost apart from CPU contention:
on a machine shared with other work, two runs at once may get less than two cores, which shows as a
longer wall time per run at the same CPU time (and as a worker CPU utilisation, CPU time over busy
wall × workers, below 100 %). The three measurements alternate for ``rounds`` rounds; the figures are
medians of the per-round values.
"""

from __future__ import annotations

import shutil
import statistics
import tempfile
from pathlib import Path

from sim.sweep.runner import run_sweep
from sim.sweep.spec import sweep_from_dict

TARGETS = {"efficiency_2": 0.8, "ray_vs_local": 0.9, "overhead": 0.02}


def bench_sweep_file(runs: int, job: str, seconds: float) -> dict:
    options = (
        {"seconds": seconds}
        if job == "drive"
        else {"loop": "speed", "short": True}
        if job == "tune"
        else {"keep_outputs": False}
    )
    speeds = [round(0.5 + 0.05 * i, 3) for i in range(runs)]
    return {
        "name": f"bench_{job}",
        "job": job,
        "job_options": options,
        "base": {"path": "tiny"},
        "time_limit_s": 3600.0,
        "axes": [{"path": "stack.patrol.follower.v_max", "values": speeds}],
    }


def _measure(sweep, backend: str, workers: int) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix=f"spr-bench-sweep-{backend}{workers}-"))
    try:
        o = run_sweep(sweep, tmp, backend=backend, workers=workers, warm_all=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if o.failed:
        raise RuntimeError(f"bench sweep: {len(o.failed)} runs failed on {backend} with {workers} workers")
    n = len(o.executed)
    return {
        "backend": backend,
        "workers": workers,
        "runs": n,
        "busy_wall_s": o.busy_wall_s,
        "wall_s": o.wall_s,
        "startup_s": o.wall_s - o.busy_wall_s,
        "throughput_runs_per_s": n / o.busy_wall_s,
        "run_s": o.run_s,
        "slot_s": o.slot_s,
        "overhead": (o.slot_s - o.run_s) / o.slot_s,
        "mean_run_s": o.run_s / n,
        "mean_cpu_s": o.cpu_s / n,
        "overhead_ms": 1e3 * (o.slot_s - o.run_s) / n,
    }


def _median(ms: list[dict], key: str) -> float:
    return float(statistics.median(m[key] for m in ms))


def bench_sweep(
    runs: int = 6, job: str = "drive", seconds: float = 30.0, with_ray: bool = True, rounds: int = 3
) -> dict:
    """Alternate local-1, local-2 (and Ray-2) measurements ``rounds`` times; figures are medians over
    the rounds (the ratios per round, so a load swing during one round does not bias both sides)."""
    sweep = sweep_from_dict(bench_sweep_file(runs, job, seconds), "<bench sweep>")
    ray_ok = False
    if with_ray:
        try:
            import ray as _ray  # noqa: F401

            ray_ok = True
        except ImportError:
            pass
    per = {"local_1": [], "local_2": [], "ray_2": []}
    for _ in range(rounds):
        per["local_1"].append(_measure(sweep, "local", 1))
        per["local_2"].append(_measure(sweep, "local", 2))
        if ray_ok:
            per["ray_2"].append(_measure(sweep, "ray", 2))
    for ms in per.values():
        for m in ms:
            m["utilisation"] = m["mean_cpu_s"] * m["runs"] / (m["busy_wall_s"] * m["workers"])
    speedups = [a["busy_wall_s"] / b["busy_wall_s"] for a, b in zip(per["local_1"], per["local_2"])]
    speedup = float(statistics.median(speedups))
    res = {
        "runs": runs,
        "job": job,
        "seconds": seconds,
        "rounds": rounds,
        "measurements": per,
        "speedup_2": speedup,
        "speedup_2_rounds": speedups,
        "efficiency_2": speedup / 2.0,
        "overhead": max(_median(ms, "overhead") for ms in per.values() if ms),
        "targets": TARGETS,
    }
    l1, l2 = per["local_1"], per["local_2"]
    rows = [
        (
            "mean CPU time per run, local 1 / 2 workers [s]",
            f"{_median(l1, 'mean_cpu_s'):.2f} / {_median(l2, 'mean_cpu_s'):.2f}",
            "",
        ),
        (
            "mean wall time per run, local 1 / 2 workers [s]",
            f"{_median(l1, 'mean_run_s'):.2f} / {_median(l2, 'mean_run_s'):.2f}",
            "",
        ),
        (
            "worker CPU utilisation, local 1 / 2 workers",
            f"{_median(l1, 'utilisation'):.0%} / {_median(l2, 'utilisation'):.0%}",
            "",
        ),
        (
            "local busy wall, 1 / 2 workers [s]",
            f"{_median(l1, 'busy_wall_s'):.1f} / {_median(l2, 'busy_wall_s'):.1f}",
            "",
        ),
        (
            "pool start-up, 1 / 2 workers [s]",
            f"{_median(l1, 'startup_s'):.1f} / {_median(l2, 'startup_s'):.1f}",
            "",
        ),
        ("speedup(2) per round", " ".join(f"{x:.2f}" for x in speedups), ""),
        ("scaling efficiency speedup(2)/2 (median)", f"{speedup / 2:.2f}", f">= {TARGETS['efficiency_2']}"),
        (
            "per-run overhead outside the run, local 1 / 2",
            f"{_median(l1, 'overhead'):.2%} / {_median(l2, 'overhead'):.2%}",
            f"<= {TARGETS['overhead']:.0%}",
        ),
        (
            "per-run overhead outside the run, local 1 / 2 [ms]",
            f"{_median(l1, 'overhead_ms'):.1f} / {_median(l2, 'overhead_ms'):.1f}",
            "",
        ),
    ]
    if ray_ok:
        rr = per["ray_2"]
        ratios = [r["throughput_runs_per_s"] / b["throughput_runs_per_s"] for r, b in zip(rr, l2)]
        res["ray_vs_local"] = float(statistics.median(ratios))
        res["ray_vs_local_rounds"] = ratios
        rows += [
            (
                "Ray busy wall, 2 workers [s] (start-up [s])",
                f"{_median(rr, 'busy_wall_s'):.1f} ({_median(rr, 'startup_s'):.1f})",
                "",
            ),
            ("worker CPU utilisation, Ray 2 workers", f"{_median(rr, 'utilisation'):.0%}", ""),
            ("Ray / local throughput per round", " ".join(f"{x:.2f}" for x in ratios), ""),
            (
                "Ray / local throughput, 2 workers (median)",
                f"{res['ray_vs_local']:.2f}",
                f">= {TARGETS['ray_vs_local']}",
            ),
            (
                "per-run overhead outside the run, Ray",
                f"{_median(rr, 'overhead'):.2%}",
                f"<= {TARGETS['overhead']:.0%}",
            ),
            ("per-run overhead outside the run, Ray [ms]", f"{_median(rr, 'overhead_ms'):.1f}", ""),
        ]
    elif with_ray:
        res["ray_skipped"] = 'ray not installed (pip install "spr-twin[cluster]")'
    res["table"] = rows
    return res
