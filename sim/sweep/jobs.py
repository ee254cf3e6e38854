"""What one run of a sweep does: a *job* takes the resolved scenario and returns a nested metrics dict.

Built-in jobs (``job = ...`` in the sweep file):

* ``run`` — the closed-loop patrol of ``spr run`` (:func:`sim.runs.patrol.run`), its metrics
  (docs/architecture.md, Metrics); its outputs go to ``<out>/runs/<key>/``
  (``job_options.keep_outputs = false``: a temporary folder, deleted).
* ``drive`` — open-loop drive on flat ground through the low-level loops (``spr drive``) at the scenario's
  cruise speed ``stack.patrol.follower.v_max``; options ``seconds`` (2.0), ``steer_deg`` (0.0),
  ``physics_dt`` (0.002). Cheap: for checking a sweep set-up and for the backend tests and benchmark.
* ``tune`` — one closed-loop PID test (``spr tune``'s cost) of the scenario's robot gains; options ``loop``
  (``speed``/``steering``), ``short`` (false).

Any other job is ``package.module:function`` with the signature of :data:`JobFn`, imported in the worker.
A job runs inside a worker process; :func:`execute` turns whatever happens into one result record.

A built-in job's options are a model (:data:`OPTIONS`) and its metric names are known (:func:`metric_names`),
so a sweep file with an unknown option or metric is refused when it is loaded. A function job may say
which metrics it returns with a ``metric_names`` attribute (a set of dotted paths); without one, its
metric names are taken as given.
"""

from __future__ import annotations

import importlib
import math
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

from pydantic import Field

from robot.config import ConfigError, Strict, validate

JobFn = Callable[[Any, dict, Path], dict]
"""``fn(scenario: sim.scenario.Scenario, options: dict, run_dir: Path) -> metrics (nested dict)``."""

DEFAULT_METRICS = {
    "run": [
        "markings.recall",
        "markings.precision",
        "spots.overall.f1",
        "occupancy.overall.accuracy",
        "localisation.stack.ate_rmse_m",
        "control.cross_track_rmse_m",
        "run.real_time_factor",
    ],
    "drive": ["drive.x_m", "drive.y_m", "drive.yaw_rad", "drive.distance_m", "drive.mean_speed_mps"],
    "tune": [
        "tune.cost",
        "tune.rise_time",
        "tune.overshoot_pct",
        "tune.settling_time",
        "tune.rmse",
        "tune.effort",
    ],
}


class RunOptions(Strict):
    keep_outputs: bool = Field(True, description="keep each run's outputs in runs/<key>/")


class DriveOptions(Strict):
    seconds: float = Field(2.0, gt=0.0, le=3600.0, description="[s] sim time driven")
    steer_deg: float = Field(0.0, ge=-90.0, le=90.0, description="[deg] steering set-point")
    physics_dt: float = Field(0.002, gt=0.0, le=0.01, description="[s] physics step")


class TuneOptions(Strict):
    loop: Literal["speed", "steering"] = "speed"
    short: bool = Field(False, description="the short test plan")


OPTIONS: dict[str, type[Strict]] = {"run": RunOptions, "drive": DriveOptions, "tune": TuneOptions}
"""the options (``job_options``) each built-in job takes"""

DRIVE_METRICS = ("x_m", "y_m", "yaw_rad", "distance_m", "mean_speed_mps", "final_speed_mps")


def job_run(scenario, options: dict, run_dir: Path) -> dict:
    from sim.runs.patrol import run

    if not RunOptions.model_validate(options).keep_outputs:
        import shutil
        import tempfile

        tmp = Path(tempfile.mkdtemp(prefix="spr-sweep-"))
        try:
            return run(scenario, tmp / "out").metrics
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return run(scenario, run_dir).metrics


def job_drive(scenario, options: dict, run_dir: Path) -> dict:
    from sim.runs.drive import run_drive

    o = DriveOptions.model_validate(options)
    seconds = o.seconds
    rows = run_drive(
        scenario.robot,
        scenario.stack.patrol.follower.v_max,
        math.radians(o.steer_deg),
        seconds,
        seed=scenario.seed,
        physics_dt=o.physics_dt,
    )
    xs = [r[1] for r in rows]
    ys = [r[2] for r in rows]
    dist = sum(math.hypot(x1 - x0, y1 - y0) for x0, y0, x1, y1 in zip(xs, ys, xs[1:], ys[1:]))
    values = (xs[-1], ys[-1], rows[-1][3], dist, dist / seconds, rows[-1][4])
    return {"drive": dict(zip(DRIVE_METRICS, values))}


def job_tune(scenario, options: dict, run_dir: Path) -> dict:
    from sim.tune.trials import evaluate, plan_for

    o = TuneOptions.model_validate(options)
    cfg = scenario.robot
    gains = getattr(cfg.control, o.loop)
    score, _trace = evaluate(cfg, o.loop, gains, plan_for(o.loop, o.short), seed=scenario.seed)
    return {"tune": {**score.row(), "failed": bool(score.failed)}}


BUILTIN: dict[str, JobFn] = {"run": job_run, "drive": job_drive, "tune": job_tune}


def default_metrics(job: str) -> list[str]:
    return list(DEFAULT_METRICS.get(job, []))


def resolve_job(name: str) -> JobFn:
    if name in BUILTIN:
        return BUILTIN[name]
    mod, _, attr = name.partition(":")
    fn = getattr(importlib.import_module(mod), attr)
    if not callable(fn):
        raise TypeError(f"job {name!r} is not callable")
    return fn


def check_job(name: str, source: str) -> None:
    """Reject an unknown job name at load time (one line)."""
    if name in BUILTIN:
        return
    if ":" not in name:
        raise ConfigError(
            f"{source}: job: unknown job {name!r} (expected {', '.join(BUILTIN)} or package.module:function)"
        )
    try:
        resolve_job(name)
    except (ImportError, AttributeError, TypeError) as err:
        raise ConfigError(f"{source}: job: cannot load {name!r}: {err}") from None


def check_options(name: str, options: dict, source: str) -> None:
    """Reject options a built-in job does not take, or of the wrong type (one line)."""
    if name in OPTIONS:
        validate(OPTIONS[name], options, f"{source}: job_options")


def metric_names(name: str) -> tuple[frozenset[str], tuple[str, ...]] | None:
    """What a job returns: (dotted metric names, prefixes under which any name is taken — tables whose
    keys depend on the run, such as ``run.timing_s``); None when the job does not say."""
    if name == "run":
        from sim.runs.patrol import metric_names as run_metrics

        return run_metrics()
    if name == "drive":
        return frozenset(f"drive.{k}" for k in DRIVE_METRICS), ()
    if name == "tune":
        from sim.tune.trials import Score

        keys = Score(math.nan, None, math.nan, math.nan).row()
        return frozenset({*(f"tune.{k}" for k in keys), "tune.failed"}), ()
    declared = getattr(resolve_job(name), "metric_names", None)
    return None if declared is None else (frozenset(declared), ())


def check_metrics(name: str, metrics: list[str], source: str) -> None:
    """Reject a metric name the job does not return (one line naming it), before any run."""
    known = metric_names(name)
    if known is None:
        return
    names, open_prefixes = known
    for i, m in enumerate(metrics):
        if m not in names and not any(m.startswith(p + ".") for p in open_prefixes):
            near = sorted(n for n in names if n.split(".")[-1] == m.split(".")[-1])[:3]
            hint = f"; did you mean {', '.join(near)}?" if near else ""
            raise ConfigError(f"{source}: metrics.{i}: job {name!r} has no metric {m!r}{hint}")


def pick(metrics: dict, dotted: str) -> Any:
    """The value at a dotted path of a nested metrics dict (None when absent); numbers as floats."""
    node: Any = metrics
    for p in dotted.split("."):
        if isinstance(node, dict) and p in node:
            node = node[p]
        elif isinstance(node, (list, tuple)) and p.isdigit() and int(p) < len(node):
            node = node[int(p)]
        else:
            return None
    if hasattr(node, "item"):  # numpy scalars
        node = node.item()
    if isinstance(node, (dict, list, tuple)):
        return None
    return node


def execute(task: dict) -> dict:
    """Run one task in this process and return its record (never raises for a job error):
    ``{"key", "status": "ok"|"error", "error", "metrics": {name: value}, "missing": [names], "run_s",
    "cpu_s"}`` (wall and CPU time of this process inside the run [s]). A failed job's whole traceback
    goes to the task's ``traceback_file`` (when it names one; its path is the record's ``traceback``)."""
    from robot.config import validate
    from sim.scenario import Scenario

    t0, c0 = time.perf_counter(), time.process_time()
    rec = {
        "key": task["key"],
        "status": "ok",
        "error": "",
        "metrics": {},
        "missing": [],
        "run_s": math.nan,
        "cpu_s": math.nan,
    }
    try:
        sc = validate(Scenario, task["scenario"], f"run {task['key']}")
        fn = resolve_job(task["job"])
        run_dir = Path(task["run_dir"])
        metrics = fn(sc, dict(task["options"]), run_dir)
        for name in task["metrics"]:
            v = pick(metrics, name)
            rec["metrics"][name] = v
            if v is None:
                rec["missing"].append(name)
    except Exception as err:  # a job's own failure is data, not a crash of the sweep
        from sim.runs.outputs import atomic_write_text, error_line

        rec["status"] = "error"
        rec["error"] = error_line(err)
        if task.get("traceback_file"):
            text = "".join(traceback.format_exception(type(err), err, err.__traceback__))
            rec["traceback"] = str(atomic_write_text(task["traceback_file"], text))
    else:
        if task.get("traceback_file"):  # a retried run that now succeeds: its old traceback is stale
            Path(task["traceback_file"]).unlink(missing_ok=True)
    rec["run_s"] = time.perf_counter() - t0
    rec["cpu_s"] = time.process_time() - c0
    return rec


def lost_record(key: str, reason: str, wall_s: float) -> dict:
    """The record of a run its pool lost (the worker died or ran out of time): ``status`` error with
    ``reason``, no metrics, ``run_s`` NaN and ``wall_s`` [s] the slot spent on it."""
    return {
        "key": key,
        "status": "error",
        "error": reason,
        "metrics": {},
        "missing": [],
        "run_s": math.nan,
        "wall_s": wall_s,
    }
