"""Run a sweep: skip the runs already recorded, dispatch the rest to a backend, append one row per run.

The parent only dispatches and writes; every run happens in a worker (:mod:`sim.sweep.local`,
:mod:`sim.sweep.ray_backend`). A run's inputs are its resolved scenario, job and options alone (its seed
is in the scenario, from the sweep), so its result does not depend on the backend, the worker count or
the order runs finish in. Ctrl-C (KeyboardInterrupt) stops the workers, keeps every row written and
returns with ``interrupted``; the same call later runs only what is missing.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from robot.config import ConfigError
from sim.runs.outputs import atomic_write_text, check_output_dir, write_marker
from sim.sweep.results import ResultsTable, columns, latest_by_key
from sim.sweep.spec import RunSpec, Sweep

POLL_S = 0.25  # [s] the dispatcher's wake-up period (progress, deadlines)
TRACEBACKS = "tracebacks"  # the folder of the failed runs' tracebacks
FAILURES = "failures.json"  # the failed runs: index, key, error, traceback file


@dataclass
class SweepOutcome:
    total: int
    skipped: int  # recorded before this call
    executed: list[str] = field(default_factory=list)  # keys run by this call, in completion order
    failed: list[str] = field(default_factory=list)
    interrupted: bool = False
    wall_s: float = 0.0
    run_s: float = 0.0  # sum of the time spent inside the jobs [s]
    cpu_s: float = 0.0  # sum of the CPU time of the workers inside the jobs [s]
    slot_s: float = 0.0  # sum of dispatch-to-result times [s]
    busy_wall_s: float = 0.0  # first dispatch to last result [s] (throughput without pool start-up)

    @property
    def ok(self) -> int:
        return len(self.executed) - len(self.failed)


def _finite(v) -> float:
    return v if isinstance(v, float) and math.isfinite(v) else 0.0


def make_backend(backend: str, workers: int | None, address: str | None, job: str = ""):
    if backend == "local":
        if address is not None:
            raise ConfigError("--address: only for --backend ray")
        from sim.sweep.local import LocalPool

        return LocalPool(workers or os.cpu_count() or 1, job)
    if backend == "ray":
        from sim.sweep.ray_backend import RayPool

        return RayPool(workers, address, job)
    raise ConfigError(f"--backend: expected local or ray, got {backend!r}")


def task_of(sweep: Sweep, run: RunSpec, out: Path) -> dict:
    return {
        "key": run.key,
        "job": sweep.file.job,
        "options": dict(sweep.file.job_options),
        "scenario": run.scenario_data,
        "metrics": sweep.metric_names,
        "time_limit_s": sweep.file.time_limit_s,
        "run_dir": str(Path(out).resolve() / "runs" / run.key),
        "traceback_file": str(traceback_path(out, run.key)),
    }


def traceback_path(out: str | Path, key: str) -> Path:
    """Where a failed run's traceback goes: ``<out>/tracebacks/<key>.txt``."""
    return Path(out).resolve() / TRACEBACKS / f"{key}.txt"


def failures(out: str | Path, rows: list[dict]) -> list[dict]:
    """The runs whose latest row failed, by index: ``index``, ``key``, ``error`` (one line) and
    ``traceback`` (its file relative to ``out``, None when the run left none: a worker that died or ran
    out of time)."""
    out = Path(out)
    bad = sorted((r for r in latest_by_key(rows).values() if r["status"] != "ok"), key=lambda r: r["index"])
    return [
        {
            "index": r["index"],
            "key": r["key"],
            "error": r["error"],
            "traceback": f"{TRACEBACKS}/{r['key']}.txt" if traceback_path(out, r["key"]).is_file() else None,
        }
        for r in bad
    ]


def row_of(run: RunSpec, rec: dict, backend: str) -> dict:
    err = rec.get("error", "")
    if rec["status"] == "ok" and rec.get("missing"):
        err = "missing metrics: " + ", ".join(rec["missing"])
    return {
        "key": run.key,
        "index": run.index,
        "status": rec["status"],
        "error": err,
        "seed": run.seed,
        "repeat": run.repeat,
        **run.params,
        **rec.get("metrics", {}),
        "run_s": rec.get("run_s"),
        "cpu_s": rec.get("cpu_s"),
        "wall_s": rec.get("wall_s"),
        "backend": backend,
    }


def _recorded(prev: dict | None, retry_failed: bool) -> bool:
    """A run with this latest row needs no new run."""
    return prev is not None and not (retry_failed and prev["status"] != "ok")


def pending_runs(sweep: Sweep, rows: list[dict], retry_failed: bool = False) -> Iterator[RunSpec]:
    """The runs of ``sweep`` not recorded in ``rows`` (or recorded failed, with ``retry_failed``), made
    one by one as they are asked for."""
    done = latest_by_key(rows)
    return (r for r in sweep.iter_runs() if not _recorded(done.get(r.key), retry_failed))


def run_sweep(
    sweep: Sweep,
    out: str | Path,
    backend: str = "local",
    workers: int | None = None,
    address: str | None = None,
    retry_failed: bool = False,
    progress: Callable[[int, int, dict | None], None] | None = None,
    warm_all: bool = False,
) -> SweepOutcome:
    """Run every missing run of ``sweep`` into ``out`` (``results.csv``, ``sweep.json``, ``runs/``; the
    runs recorded failed in ``failures.json``, their tracebacks in ``tracebacks/``).

    ``progress(done, total, row)`` is called once at the start (row None) and after every run.
    ``warm_all``: dispatch nothing until every worker has warmed up (benchmarks)."""
    out = check_output_dir(out, "sweep")
    table = ResultsTable(out, columns(sweep.param_names, sweep.metric_names))
    write_marker(out, "sweep", complete=False)
    atomic_write_text(out / "sweep.json", json.dumps(sweep.describe(), indent=2, default=str) + "\n")
    recorded = latest_by_key(table.rows())
    # runs are made one by one as workers free up; `done` counts the recorded ones met on the way
    outcome = SweepOutcome(total=sweep.count, skipped=0)
    done = sum(_recorded(row, retry_failed) for row in recorded.values())
    if progress is not None:
        progress(min(done, outcome.total), outcome.total, None)
    t0 = time.perf_counter()
    runs = sweep.iter_runs()
    by_key: dict[str, RunSpec] = {}

    def next_pending() -> RunSpec | None:
        for r in runs:
            if _recorded(recorded.get(r.key), retry_failed):
                outcome.skipped += 1
                continue
            return r
        return None

    queue: list[RunSpec] = []
    first = next_pending()
    if first is None:
        outcome.wall_s = time.perf_counter() - t0
        atomic_write_text(out / FAILURES, json.dumps(failures(out, table.rows()), indent=2) + "\n")
        write_marker(out, "sweep", complete=True)
        return outcome
    queue.append(first)
    pool = make_backend(backend, workers, address, sweep.file.job)
    t_first = t_last = None
    exhausted = False
    try:
        while warm_all and pool.idle < pool.workers:
            pool.wait(POLL_S)
        while queue or pool.busy or not exhausted:
            while pool.idle > 0 and (queue or not exhausted):
                if not queue:
                    nxt = next_pending()
                    if nxt is None:
                        exhausted = True
                        break
                    queue.append(nxt)
                run = queue.pop(0)
                by_key[run.key] = run
                pool.submit(task_of(sweep, run, out))
                t_first = t_first or time.perf_counter()
            for rec in pool.wait(POLL_S):
                run = by_key.pop(rec["key"])
                row = row_of(run, rec, pool.name)
                table.append(row)
                outcome.executed.append(run.key)
                if rec["status"] != "ok":
                    outcome.failed.append(run.key)
                outcome.run_s += _finite(rec.get("run_s"))
                outcome.cpu_s += _finite(rec.get("cpu_s"))
                outcome.slot_s += rec.get("wall_s") or 0.0
                done += 1
                t_last = time.perf_counter()
                if progress is not None:
                    progress(min(done, outcome.total), outcome.total, row)
    except KeyboardInterrupt:
        outcome.interrupted = True
        pool.close(kill=True)
        pool = None
    finally:
        if pool is not None:
            pool.close()
        outcome.wall_s = time.perf_counter() - t0
        if t_first is not None and t_last is not None:
            outcome.busy_wall_s = t_last - t_first
    atomic_write_text(out / FAILURES, json.dumps(failures(out, table.rows()), indent=2) + "\n")
    if not outcome.interrupted and not outcome.failed:
        write_marker(out, "sweep", complete=True)
    return outcome
