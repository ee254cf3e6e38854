"""The stack of ``spr run`` on the real robot or on recorded logs. Only robot-side modules and the
MuJoCo-free parts of the twin are imported.

* :func:`run_robot` (``spr robot run``) builds the backend (:class:`robot.real.RealRobot` or
  :class:`robot.replay.ReplayRobot`) and the :class:`robot.stack.Stack` from ``robot.toml``
  (:mod:`robot.runner`), runs it and writes ``map.geojson`` and ``run.json``;
* :func:`run_patrol_logs` (``spr robot patrol``) replays the logs of repeated patrols of one lot, each
  through its own stack as ``run_robot`` does with the LRF inspector beside it
  (:class:`sim.runs.history.LrfBeside`), and runs the multi-patrol inspection
  (:func:`mapping.history.inspect`) on what they mapped: the history files of ``spr patrol``
  (:mod:`sim.runs.history`), with no ground truth.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from robot.config import ConfigError

if TYPE_CHECKING:
    from mapping.history import Inspection


def check_config(config: Path) -> str:
    """Validate ``config`` as far as possible without hardware: the file, the route, the stack."""
    from robot.runner import load_run_config

    cfg = load_run_config(config)
    _, route = _stack(cfg, config)
    r = cfg.real
    devices = [k for k in ("vesc", "steering", "lidar", "lrf", "gnss", "imu") if getattr(r, k).port]
    devices += [f"camera {c.name}" for c in r.cameras]
    return f"route of {len(route)} points; devices: {', '.join(devices) or 'none'}"


def _stack(cfg, config: Path):
    """A fresh stack of ``cfg`` (read from the file ``config``) and its route (N, 2) [m]."""
    from robot.runner import load_route
    from robot.stack import Stack

    route = load_route(cfg, Path(config).parent)
    return Stack(cfg.robot, cfg.stack, route, (cfg.origin.lat, cfg.origin.lon), cfg.start.pose()), route


def _replay(cfg, log: Path, realtime: bool = False):
    """The log as a robot on the control-tick grid."""
    from robot.replay import ReplayRobot
    from robot.runner import TickReplay, replay_config

    rc = replay_config(cfg).model_copy(update={"realtime": realtime})
    return TickReplay(ReplayRobot(rc, log), cfg.robot.control.dt)


def _run_summary(backend: str, res, stack, snap, robot) -> dict:
    """``run.json``: ticks, why it stopped, faults with time and source, time per component."""
    device_faults = getattr(getattr(robot, "faults", None), "entries", [])  # RealRobot's FaultLog
    faults = [list(f) for f in snap.faults] + [list(f) for f in device_faults]
    if backend == "replay":
        faults += [[0.0, "replay", w] for w in robot.inner.warnings]
    return {
        "backend": backend,
        "ticks": res.ticks,
        "time_s": res.sim_time,
        "stopped_by": res.stopped_by,
        "patrol_completed": bool(stack.done),
        "spots": len(snap.spots),
        "segments": len(snap.segments),
        "perception_frames": stack.perception_frames,
        "faults": faults,
        "timing_s": stack.timing.seconds,
    }


def run_robot(
    config: Path,
    backend: str,
    log: Path | None,
    record: Path | None,
    record_format: str,
    out: Path,
    duration: float | None,
    realtime: bool = False,
    progress=None,
    compress: str = "none",
) -> dict:
    """Build the backend and the stack from ``config``, run, write ``out``/map.geojson and run.json.
    ``progress(t, length)``: ``t`` [s] run so far of ``length`` [s] (the log's or ``duration``; None
    when unknown); ``compress``: the ``record`` log's (:mod:`robot.logwriter`)."""
    from mapping import geojson
    from mapping.geo import LocalProjection
    from robot.runner import load_run_config, run_stack
    from robot.stack import map_collection
    from sim.runs.outputs import atomic_write_text, output_dir

    cfg = load_run_config(config)
    stack, _ = _stack(cfg, config)
    if backend == "replay":
        robot = _replay(cfg, log, realtime)
    else:
        from robot.real import RealRobot

        robot = RealRobot(cfg.real, cfg.robot)
    limit = cfg.duration_s if duration is None else duration
    length = limit or None
    if backend == "replay":
        in_log = robot.inner.end_time - robot.clock()
        length = min(length or in_log, in_log)
    writer = None
    if record is not None:
        from robot.logwriter import LogWriter, sensor_frames

        writer = LogWriter(record, record_format, mounts=sensor_frames(cfg.robot), compress=compress)
    try:
        res = run_stack(
            robot,
            stack,
            cfg.robot.control.dt,
            limit,
            frame_hook=None if writer is None else writer.write_frame,
            progress=None if progress is None else (lambda t: progress(t, length)),
        )
    finally:
        robot.close()
        if writer is not None:
            writer.close()
    snap = stack.snapshot()
    summary = _run_summary(backend, res, stack, snap, robot)
    proj = LocalProjection(cfg.origin.lat, cfg.origin.lon)
    with output_dir(out) as tmp:
        atomic_write_text(tmp / "map.geojson", geojson.dumps(map_collection(snap, proj)))
        atomic_write_text(tmp / "run.json", json.dumps(summary, indent=2, default=str) + "\n")
    return summary


# ------------------------------------------------------------------------------------------ patrols
COMPARED = ("robot", "stack", "origin")  # what the logs' own configs must agree on
UNIX_TIME_FROM = 1e9  # [s] log stamps from here on (September 2001) are taken as Unix time


@dataclasses.dataclass
class LogPatrols:
    """What :func:`run_patrol_logs` did: the inspection, ``summary.json``'s content, the files written."""

    inspection: Inspection
    summary: dict
    files: list[str]


def _difference(a, b, path: str = "") -> str | None:
    """The first field (dotted path) where the plain data ``a`` and ``b`` differ, else None."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b), key=str):
            d = _difference(a.get(k), b.get(k), f"{path}.{k}" if path else str(k))
            if d is not None:
                return d
        return None
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)) and len(a) == len(b):
        for i, (x, y) in enumerate(zip(a, b)):
            d = _difference(x, y, f"{path}[{i}]")
            if d is not None:
                return d
        return None
    return None if a == b else path


def _check_logs(cfg, config: Path, logs: Sequence[Path]) -> list[float]:
    """Every log exists, replays with ``cfg``'s topic map, and (when it carries the ``robot.toml`` that
    ``spr record`` / ``spr patrol --record`` writes beside it) was made with the same robot, stack and
    origin as ``cfg``; returns each log's first time stamp [s]. One-line ConfigError otherwise."""
    from robot.runner import load_run_config
    from sim.runs.record import sidecar

    if len(logs) < 2:
        raise ConfigError(f"--log: repeated patrols need at least 2 logs, got {len(logs)}")
    mine = cfg.model_dump(include=set(COMPARED))
    starts = []
    for log in logs:
        if not Path(log).exists():
            raise ConfigError(f"--log {log}: no such file or folder")
        own = sidecar(Path(log), "robot.toml")
        if own.is_file() and own.resolve() != Path(config).resolve():
            diff = _difference(mine, load_run_config(own).model_dump(include=set(COMPARED)))
            if diff is not None:
                raise ConfigError(f"--log {log}: recorded with another config than {config} ({own}: {diff})")
        with warnings.catch_warnings():  # missing optional topics: reported when the log is replayed
            warnings.simplefilter("ignore")
            robot = _replay(cfg, Path(log))
        starts.append(robot.clock())
        robot.close()
    return starts


def _schedule(starts: Sequence[float], times: Sequence[str] | None, logs: Sequence[Path]):
    """Patrol times: ``times`` (HH:MM[:SS], one per log), else the logs' first time stamps (labelled as
    UTC dates when they are Unix times, else as seconds of the log's clock); they must increase."""
    from sim.runs.history import Schedule
    from sim.world.timeline import format_clock, parse_clock

    if times:
        if len(times) != len(logs):
            raise ConfigError(f"--time: {len(times)} times for {len(logs)} logs (give one per log)")
        secs = tuple(parse_clock(t, "--time") for t in times)
        sched = Schedule(secs, tuple(format_clock(t) for t in secs), time_of_day=True)
    elif min(starts) >= UNIX_TIME_FROM:
        utc = datetime.UTC
        labels = tuple(datetime.datetime.fromtimestamp(t, utc).strftime("%Y-%m-%d %H:%M:%S") for t in starts)
        sched = Schedule(tuple(float(t) for t in starts), labels, time_of_day=False)
    else:  # e.g. a robot's monotonic clock: seconds since it booted
        sched = Schedule(
            tuple(float(t) for t in starts), tuple(f"{t:.0f} s" for t in starts), time_of_day=False
        )
    for k in range(1, len(logs)):
        if sched.times_s[k] <= sched.times_s[k - 1]:
            where = "--time" if times else "the logs' first time stamps"
            raise ConfigError(
                f"{where}: patrol {k} ({logs[k]}, {sched.labels[k]}) is not after patrol {k - 1} "
                f"({sched.labels[k - 1]}); give the logs in patrol order"
                + ("" if times else ", or their times with --time HH:MM")
            )
    return sched


def run_patrol_logs(
    config: Path,
    logs: Sequence[Path],
    out: Path,
    times: Sequence[str] | None = None,
    long_term_patrols: int | None = None,
    long_term_h: float | None = None,
    same_vehicle_m: float | None = None,
    progress=None,
) -> LogPatrols:
    """Replay ``logs`` (one patrol each, in order) through the stack of ``config``, inspect, and write
    into ``out`` (atomically): the history files, ``summary.json``, ``config.resolved.toml`` and per
    patrol ``patrol_<k>/map.geojson``, ``run.json``, ``lrf_points.npz``. Occupancy source and
    footprint overlap are the config's ``stack.mapping``; the long-term limits and the same-vehicle
    distance default to :class:`mapping.history.HistoryConfig`'s. ``progress(k, t)``: patrol k at
    log time t [s]. Every input is checked before the first log is replayed."""
    from mapping import geojson
    from mapping.geo import LocalProjection
    from mapping.history import HistoryConfig, inspect, summary
    from robot.config import dump_toml
    from robot.runner import load_run_config, run_stack
    from robot.stack import map_collection
    from sim.runs.history import (
        LrfBeside,
        long_term_rule,
        patrol_data,
        report_md,
        write_history,
        write_patrol,
    )
    from sim.runs.outputs import atomic_write_text, check_output_dir, output_dir
    from sim.runs.patrol import _json_default

    out = check_output_dir(out)
    for name, v, ok, rule in (
        ("--long-term-patrols", long_term_patrols, lambda x: x >= 1, ">= 1"),
        ("--long-term-h", long_term_h, lambda x: x > 0, "> 0"),
        ("--same-vehicle-m", same_vehicle_m, lambda x: 0 < x <= 1, "in (0, 1]"),
    ):
        if v is not None and not ok(v):
            raise ConfigError(f"{name}: must be {rule}, got {v}")
    logs = [Path(x) for x in logs]
    cfg = load_run_config(config)
    _stack(cfg, config)  # a stack that cannot be built fails here, before any replay
    schedule = _schedule(_check_logs(cfg, config, logs), times, logs)
    given = {
        "long_term_patrols": long_term_patrols,
        "long_term_s": None if long_term_h is None else long_term_h * 3600.0,
        "same_vehicle_m": same_vehicle_m,
    }
    hcfg = HistoryConfig(
        occupancy=cfg.stack.mapping.occupancy_source,
        overlap=cfg.stack.mapping.occupancy.overlap_threshold,
        **{k: v for k, v in given.items() if v is not None},
    )
    proj = LocalProjection(cfg.origin.lat, cfg.origin.lon)
    data, maps, runs, path = [], [], [], None
    for k, log in enumerate(logs):
        stack, _ = _stack(cfg, config)
        robot = _replay(cfg, log)
        lrf = LrfBeside()
        try:
            res = run_stack(
                robot,
                stack,
                cfg.robot.control.dt,
                cfg.duration_s,
                progress=None if progress is None else (lambda t, k=k: progress(k, t)),
                after_step=lrf.after_step,
            )
        finally:
            robot.close()
        snap = stack.snapshot()
        inspector = lrf.inspector(stack)
        run = _run_summary("replay", res, stack, snap, robot)
        run.update(log=str(log), time=schedule.labels[k], lrf_scans=inspector.scans)
        runs.append(run)
        data.append(patrol_data(snap, inspector))
        maps.append(geojson.dumps(map_collection(snap, proj)))
        if path is None:
            path = snap.path[:, :3]
    ins = inspect(data, schedule.times_s, hcfg)
    numbers = summary(ins)
    result = {
        "occupancy_source": hcfg.occupancy,
        "history_config": dataclasses.asdict(hcfg),
        "patrols": runs,
        "alignment": [a.as_dict() if a else None for a in ins.alignments],
        "inspection": numbers,
    }
    intro = [
        f"{len(logs)} patrols replayed from logs with `{config}`, occupancy source `{hcfg.occupancy}`, "
        f"{len(ins.ref_polygons)} mapped spots; long-term parking: {long_term_rule(hcfg)}, "
        f"{len(ins.violations)} found."
        + ("" if schedule.time_of_day else " Times are the logs' first time stamps (UTC)."),
    ]
    head = ["patrol", "time", "log", "log time [s]", "stopped by", "spots", "markings"]
    rows = [
        [str(k), r["time"], f"`{r['log']}`", f"{r['time_s']:.0f}", r["stopped_by"], str(r["spots"])]
        + [str(r["segments"])]
        for k, r in enumerate(runs)
    ]
    report = report_md("spr robot patrol", intro, (head, rows), ins, schedule, numbers)
    with output_dir(out) as tmp:
        for k, (d, run) in enumerate(zip(data, runs)):
            sub = tmp / f"patrol_{k}"
            write_patrol(sub, maps[k], d)
            atomic_write_text(sub / "run.json", json.dumps(run, indent=2, default=str) + "\n")
        write_history(tmp, ins, data, schedule, proj, path, report)
        atomic_write_text(tmp / "summary.json", json.dumps(result, indent=2, default=_json_default) + "\n")
        atomic_write_text(tmp / "config.resolved.toml", dump_toml(cfg))
        files = sorted(p.name for p in tmp.iterdir())
    return LogPatrols(ins, result, files)
