"""The stack of ``spr run`` on the real robot or on recorded logs. Only robot-side modules and the
MuJoCo-free parts of the twin are imported.

* :func:`run_robot` (``spr robot run``) builds the backend (:class:`robot.real.RealRobot` or
  :class:`robot.replay.ReplayRobot`) and the :class:`robot.stack.Stack` from ``robot.toml``
  (:mod:`robot.runner`), runs it (a log to its end) and writes ``map.geojson``, ``run.json`` (with the
  final pose and what the estimator fused and rejected), ``localisation.md`` and the trajectories
  ``trajectory.tum`` (the stack's pose) and ``trajectory_ekf.tum`` (the EKF's) in the TUM format;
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
import math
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
    where = "no route (a log replays without one)" if route is None else f"route of {len(route)} points"
    return f"{where}; devices: {', '.join(devices) or 'none'}"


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


def _pose_dict(row, proj) -> dict | None:
    """A path row (t, x, y, yaw) as the final pose of run.json: local metres, degrees and WGS84."""
    if row is None:
        return None
    t, x, y, yaw = (float(v) for v in row)
    lon, lat = proj.to_lonlat([[x, y]])[0]
    return {"t": t, "x": x, "y": y, "yaw_deg": math.degrees(yaw), "lat": float(lat), "lon": float(lon)}


def localisation_summary(stack, snap, robot, proj) -> dict:
    """What the estimator was given and did: readings fused or left out (and why), each measurement's
    verdicts (fused, rejected by its gate, re-acquired), the gyro bias, the final poses, and on a log
    what the replay read of each topic."""
    ekf = stack.ekf
    out = {
        "readings": dict(sorted(stack.fused.items())),
        "ekf": dict(sorted(ekf.counts.items())),
        "gyro_bias_rad_s": ekf.gyro_bias,
        "gnss_alarm": ekf.alarm,
        "final_pose": _pose_dict(snap.path[-1] if len(snap.path) else None, proj),
        "final_pose_ekf": _pose_dict(snap.ekf_path[-1] if len(snap.ekf_path) else None, proj),
        "slam": snap.slam,
    }
    replay = getattr(robot, "inner", robot)
    if hasattr(replay, "summary"):
        out["replay"] = replay.summary()
    return out


def localisation_md(loc: dict, run: dict) -> str:
    """``localisation.md``: the localisation summary as a few readable tables."""

    def table(head, rows):
        lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
        return lines + ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]

    out = [f"# Localisation: {run['backend']} run, {run['time_s']:.1f} s, stopped by {run['stopped_by']}", ""]
    for key, title in (("final_pose", "the stack's pose"), ("final_pose_ekf", "the EKF's pose")):
        p = loc.get(key)
        if p is not None:
            out.append(
                f"Final pose ({title}): x {p['x']:.2f} m, y {p['y']:.2f} m, yaw {p['yaw_deg']:.1f}°; "
                f"lat {p['lat']:.7f}, lon {p['lon']:.7f} (t = {p['t']:.2f} s)."
            )
    out += ["", "## Readings given to the estimator", ""]
    out += table(["reading", "count"], sorted(loc["readings"].items()))
    out += ["", "## What the EKF did with them", ""]
    out += table(["verdict", "count"], sorted(loc["ekf"].items()))
    out += ["", f"Gyro bias at the end: {loc['gyro_bias_rad_s']:.5f} rad/s; GNSS alarm: {loc['gnss_alarm']}."]
    rep = loc.get("replay")
    if rep:
        counts = sorted({k for c in rep["topics"].values() for k in c})
        out += ["", f"## The log: `{rep['log']}`, {rep['duration_s']:.1f} s", ""]
        out += table(
            ["topic", *counts], [[tp, *(c.get(k, 0) for k in counts)] for tp, c in rep["topics"].items()]
        )
        if rep["mounts"]:
            out += [
                "",
                "Mounts: " + ", ".join(f"{k} from {v}" for k, v in sorted(rep["mounts"].items())) + ".",
            ]
        for w in rep["warnings"]:
            out.append(f"- {w}")
    return "\n".join(out) + "\n"


def _with_faults(cfg, robot, stack):
    """The replay ``robot`` and ``stack`` with the config's ``[[faults]]`` injected (seeded from the
    config's name, so a replay repeats); (robot, injector)."""
    import zlib

    import numpy as np

    from robot.faults import with_faults

    return with_faults(robot, stack, cfg.faults, np.random.default_rng(zlib.crc32(cfg.name.encode())))


def _run_summary(backend: str, res, stack, snap, robot, injector=None) -> dict:
    """``run.json``: ticks, why it stopped, faults with time and source (the injected ones too), what
    the robot made of them, time per component."""
    from robot.faults import outcome

    device_faults = getattr(getattr(robot, "faults", None), "entries", [])  # RealRobot's FaultLog
    injected = [] if injector is None else injector.events.entries
    faults = sorted([*snap.faults, *device_faults, *injected], key=lambda e: e[0])
    faults = [list(f) for f in faults]
    if backend == "replay":
        faults += [[0.0, "replay", w] for w in robot.inner.warnings]
        faults += [
            [0.0, "replay", f"{tp}: no message of it reached the stack"] for tp in robot.inner.silent_topics()
        ]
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
        "fault_outcome": outcome(injector, faults, robot.clock()),
        "timing_s": stack.timing.seconds,
    }


def _last_per_stamp(path) -> tuple:
    """A path (N, 4: t [s], x, y [m], yaw [rad]) as (times, (M, 3) poses), a repeated stamp's last pose
    kept (a TUM reader associates poses by their stamps)."""
    import numpy as np

    p = np.asarray(path, dtype=float).reshape(-1, 4)
    if len(p):
        p = p[np.r_[np.diff(p[:, 0]) > 0.0, True]]
    return p[:, 0], p[:, 1:4]


def _failure(out: Path, err: Exception, backend: str, stack, robot, injector, proj):
    """The :class:`sim.runs.outputs.RunFailed` of a run that failed part-way, once ``<out>.partial``
    holds the map so far and ``run.json``: the failure and the faults logged until then."""
    from mapping import geojson
    from robot.stack import map_collection
    from sim.runs.outputs import write_failure

    t = robot.clock()
    files: dict[str, bytes] = {}
    try:
        snap = stack.snapshot()
        files["map.geojson"] = geojson.dumps(map_collection(snap, proj)).encode()
        injected = [] if injector is None else injector.events.entries
        faults = [list(f) for f in sorted([*snap.faults, *injected], key=lambda e: e[0])]
        files["run.json"] = json.dumps(
            {"backend": backend, "time_s": t, "faults": faults}, default=str
        ).encode()
    except Exception:  # the stack itself is broken: the failure alone is recorded
        pass
    return write_failure(out, "robot run", t, err, files)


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
    force: bool = False,
) -> dict:
    """Build the backend and the stack from ``config``, run, write ``out``/map.geojson and run.json.
    ``progress(t, length)``: ``t`` [s] run so far of ``length`` [s] (the log's or ``duration``; None
    when unknown); ``compress``: the ``record`` log's (:mod:`robot.logwriter`)."""
    from mapping import geojson
    from mapping.geo import LocalProjection
    from robot.hal import HardwareFault
    from robot.runner import load_run_config, run_stack
    from robot.stack import map_collection
    from sim.eval.trajectory import tum_text
    from sim.runs.outputs import atomic_write_text, check_output_dir, output_dir

    check_output_dir(out, "robot run", force)
    cfg = load_run_config(config)
    if cfg.faults and backend != "replay":
        raise ConfigError(f"{config}: faults: faults are injected on the replay backend only, not {backend}")
    stack, route = _stack(cfg, config)
    injector = None
    if backend == "replay":
        robot, injector = _with_faults(cfg, _replay(cfg, log, realtime), stack)
    else:
        from robot.real import RealRobot

        if route is None:
            raise ConfigError(f"{config}: route: the real robot needs a route ([route] waypoints or file)")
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
            until_patrol_done=backend != "replay",
        )
    except Exception as err:
        failed = _failure(
            out, err, backend, stack, robot, injector, LocalProjection(cfg.origin.lat, cfg.origin.lon)
        )
        if isinstance(err, (HardwareFault, ConfigError)):  # reported in their own words (bad input: exit 2)
            raise
        raise failed from err
    finally:
        robot.close()
        if writer is not None:
            writer.close()
    snap = stack.snapshot()
    summary = _run_summary(backend, res, stack, snap, robot, injector)
    proj = LocalProjection(cfg.origin.lat, cfg.origin.lon)
    summary["localisation"] = localisation_summary(stack, snap, robot, proj)
    with output_dir(out, "robot run", force) as tmp:
        atomic_write_text(tmp / "map.geojson", geojson.dumps(map_collection(snap, proj)))
        atomic_write_text(tmp / "run.json", json.dumps(summary, indent=2, default=str) + "\n")
        atomic_write_text(tmp / "localisation.md", localisation_md(summary["localisation"], summary))
        for name, path, what in (
            ("trajectory.tum", snap.path, "the stack's pose estimate: base_link in map"),
            ("trajectory_ekf.tum", snap.ekf_path, "the EKF's pose: base_link in map"),
        ):
            t, xyyaw = _last_per_stamp(path)
            atomic_write_text(tmp / name, tum_text(t, xyyaw, what))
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
    force: bool = False,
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

    out = check_output_dir(out, "robot patrol", force)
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
        robot, injector = _with_faults(cfg, _replay(cfg, log), stack)
        lrf = LrfBeside()
        try:
            res = run_stack(
                robot,
                stack,
                cfg.robot.control.dt,
                cfg.duration_s,
                progress=None if progress is None else (lambda t, k=k: progress(k, t)),
                after_step=lrf.after_step,
                until_patrol_done=False,
            )
        finally:
            robot.close()
        snap = stack.snapshot()
        inspector = lrf.inspector(stack)
        run = _run_summary("replay", res, stack, snap, robot, injector)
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
    with output_dir(out, "robot patrol", force) as tmp:
        for k, (d, run) in enumerate(zip(data, runs)):
            sub = tmp / f"patrol_{k}"
            write_patrol(sub, maps[k], d)
            atomic_write_text(sub / "run.json", json.dumps(run, indent=2, default=str) + "\n")
        write_history(tmp, ins, data, schedule, proj, path, report)
        atomic_write_text(tmp / "summary.json", json.dumps(result, indent=2, default=_json_default) + "\n")
        atomic_write_text(tmp / "config.resolved.toml", dump_toml(cfg))
        files = sorted(p.name for p in tmp.iterdir())
    return LogPatrols(ins, result, files)
