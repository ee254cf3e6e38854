"""``spr run``: one closed-loop patrol of a generated lot, scored against ground truth.

The world and the robot run in MuJoCo behind the sim HAL backend; the :class:`robot.stack.Stack` sees
only :class:`SensorFrame` s and drives on its *estimated* pose. Ground truth (the true trajectory, the
lot) stays here, beside the stack, for scoring. Everything is written into a temporary folder that
replaces ``out`` only when the run finished (Ctrl-C leaves the previous outputs or none).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mapping import geojson
from mapping.geo import LocalProjection
from robot.config import ConfigError, dump_toml
from robot.recorder import NullRecorder
from robot.stack import Stack, StackSnapshot, map_collection
from sim.runs.outputs import atomic_write_bytes, check_output_dir, output_dir
from sim.scenario import Scenario
from sim.timing import PATROL_PHYSICS_DT

TRUTH_DT = 0.05  # [s] ground-truth trajectory sampling for scoring
STILL_SPEED = 0.05  # [m/s] the robot stands still below this true speed
STILL_S = 1.0  # [s] a run whose safety layer latched a stop ends once the robot stood still this long
SNAPSHOT_EVERY = 60.0  # [s] sim time between the partial outputs of spr run (<out>.partial)


@dataclass
class RunResult:
    lot: object  # sim.world.lot.Lot: ground truth, for scoring only
    stack: Stack
    snapshot: StackSnapshot
    truth: np.ndarray  # (N, 5): t, x, y, yaw, v
    sim_time: float
    wall_time: float
    timing: dict[str, float] = field(default_factory=dict)
    metrics: dict = field(default_factory=dict)
    files: list[str] = field(default_factory=list)
    stopped_by: str = "duration"  # patrol done | duration | safety stop | running (a partial result)
    injector: object = None  # robot.faults.FaultInjector of the scenario's faults (None without)

    @property
    def real_time_factor(self) -> float:
        return self.sim_time / self.wall_time if self.wall_time > 0 else math.inf


def _consumed(sensors: list, stack: Stack, scenario: Scenario, frame_hook, after_step) -> list:
    """``sensors`` less the cameras whose frames nobody reads (closed): those perception does not
    process (not among ``stack.perception.cameras``, or every camera in the laser inspection mode), unless
    a frame hook or an after-step callback sees the frames or a fault is aimed at the camera. Each
    sensor's noise has its own generator, so leaving a camera out changes no other sensor's readings."""
    if frame_hook is not None or after_step is not None:
        return sensors
    wanted = set() if stack.laser_only else set(scenario.stack.perception.cameras)
    for f in scenario.faults:
        if f.sensor == "camera":
            wanted |= {f.camera} if f.camera else {c.name for c in scenario.robot.sensors.cameras}
    keep = []
    for s in sensors:
        if s.field == "cameras" and s.name not in wanted:
            s.close()
        else:
            keep.append(s)
    return keep


def simulate(
    scenario: Scenario,
    recorder=None,
    progress=None,
    frame_hook=None,
    lot=None,
    seed_offset=None,
    after_step=None,
    snapshots=None,
    on_error=None,
) -> RunResult:
    """Run the patrol; ``progress(fraction, sim_t)`` is called now and then; ``frame_hook(frame)``, if
    given, sees every SensorFrame the stack gets (``spr record`` writes them to a log);
    ``after_step(frame, stack)`` runs after each stack tick. ``lot``: patrol this lot (e.g. one patrol of
    a timeline) instead of the scenario's; ``seed_offset`` gives its sensors their own noise.
    ``snapshots = (period, fn)``: ``fn(result)`` gets the result so far every ``period`` [s] of sim time.
    ``on_error(t, partial, err)`` is called when the patrol fails part-way, at sim time ``t``, before
    ``err`` is raised again: ``partial`` is the result up to then (None when even that cannot be had).

    The scenario's ``faults`` are injected (:mod:`robot.faults`). The run ends when the patrol is done,
    at ``duration_s``, or once the robot has stood still for ``STILL_S`` after its safety layer latched a
    stop (nothing but a reset would move it again)."""
    from robot.faults import with_faults
    from sim.backend import SimRobot
    from sim.sensors.factory import make_sensors
    from sim.world.build import build_world

    cfg = scenario.robot
    dt = cfg.control.dt
    rec = recorder or NullRecorder()
    if lot is None:
        lot, _appearance, spec = build_world(scenario)
    else:
        from sim.world.appearance import resolve_appearance
        from sim.world.mjcf import world_spec

        _, app_rng = scenario.rngs()  # the same ground texture and stains for every patrol of a lot
        spec = world_spec(lot, resolve_appearance(scenario.appearance, lot, app_rng), scenario.robot)
    model = spec.compile()
    noise_seed = [scenario.seed, 7] + ([] if seed_offset is None else [seed_offset])
    backend_rng, sensor_rng = np.random.default_rng(noise_seed).spawn(2)
    stack = Stack(cfg, scenario.stack, lot.route, (scenario.origin.lat, scenario.origin.lon), lot.start, rec)
    sensors = _consumed(make_sensors(model, cfg, sensor_rng), stack, scenario, frame_hook, after_step)
    robot = SimRobot(
        model,
        cfg,
        backend_rng,
        origin=(scenario.origin.lat, scenario.origin.lon),
        physics_dt=PATROL_PHYSICS_DT,
        sensors=sensors,
    )
    robot.set_pose(lot.start)
    fault_rng = np.random.default_rng(noise_seed + [11])
    hal, injector = with_faults(robot, stack, scenario.faults, fault_rng)
    truth: list[tuple[float, float, float, float, float]] = []
    wall0 = time.perf_counter()
    physics = 0.0
    t0 = t = robot.clock()
    ticks = 0
    next_truth = next_progress = t
    next_snapshot = t + (snapshots[0] if snapshots else math.inf)
    still_since = None
    stopped_by = "duration"

    def result(why: str) -> RunResult:
        timing = {"physics+sensors": physics, **stack.timing.seconds}
        truth_arr = np.asarray(truth, float).reshape(-1, 5)
        wall = time.perf_counter() - wall0
        return RunResult(
            lot, stack, stack.snapshot(), truth_arr, t, wall, timing, stopped_by=why, injector=injector
        )

    try:
        while t < scenario.duration_s:
            if stack.done:
                stopped_by = "patrol done"
                break
            frame = hal.read()
            if frame_hook is not None:
                frame_hook(frame)
            cmd = stack.step(frame)
            if after_step is not None:
                after_step(frame, stack)
            hal.send(cmd)
            ticks += 1
            t = t0 + ticks * dt  # not a running sum: that drifts off the physics-step grid
            p0 = time.perf_counter()
            hal.sleep_until(t)
            physics += time.perf_counter() - p0
            if t >= next_truth - 1e-9:
                gt = robot.ground_truth()
                truth.append((gt.stamp, gt.pose.x, gt.pose.y, gt.pose.yaw, gt.speed))
                with stack.recording():
                    rec.set_time(gt.stamp)  # the true pose of now, one tick after the stack's last
                    rec.log_pose("true", gt.pose)
                next_truth += TRUTH_DT
                latched = stack.safety.state.latched and abs(gt.speed) < STILL_SPEED
                still_since = (still_since if still_since is not None else gt.stamp) if latched else None
                if still_since is not None and gt.stamp - still_since >= STILL_S - 1e-9:
                    stopped_by = "safety stop"
                    break
            if progress is not None and t >= next_progress:
                progress(stack.patrol.progress().fraction, t)
                next_progress += 1.0
            if t >= next_snapshot - 1e-9:
                snapshots[1](result("running"))
                next_snapshot += snapshots[0]
        stack.close()  # the frame a pipelined perception still has goes into the map
    except Exception as err:
        if on_error is not None:
            try:
                partial = result("error")
            except Exception:  # the stack itself is broken: nothing of it to keep
                partial = None
            on_error(t, partial, err)
        raise
    finally:
        stack.close(consume=False)  # no perception worker outlives the run
        robot.close()
    return result(stopped_by)


def score(map_path: Path, gt_path: Path, result: RunResult) -> dict:
    """The metrics: markings/spots/occupancy from the two files, plus localisation and control."""
    from sim.eval.metrics import control_metrics, localisation_metrics, score_files

    metrics = score_files(map_path, gt_path)
    tr, path = result.truth, result.snapshot.path
    if len(tr) and len(path):
        loc = {"stack": localisation_metrics(tr[:, 1:4], path[:, 1:4], t_true=tr[:, 0], t_est=path[:, 0])}
        ekf = result.snapshot.ekf_path
        if result.snapshot.slam and len(ekf):
            # with SLAM the EKF fuses odometry and IMU only: the dead-reckoning baseline
            dr = localisation_metrics(tr[:, 1:4], ekf[:, 1:4], t_true=tr[:, 0], t_est=ekf[:, 0])
            loc["dead_reckoning"] = dr
            a, b = loc["stack"]["ate_rmse_m"], dr["ate_rmse_m"]
            loc["ate_improvement"] = (b / a) if a and b is not None else None
        metrics["localisation"] = loc
    stack = result.stack
    if len(tr):
        metrics["control"] = control_metrics(positions=tr[:, 1:3], path=stack.patrol.path.points)
    metrics["run"] = {
        "sim_time_s": result.sim_time,
        "wall_time_s": result.wall_time,
        "real_time_factor": result.real_time_factor,
        "patrol_completed": bool(stack.done),
        "complete": result.stopped_by != "running",
        "stopped_by": result.stopped_by,
        "faults": fault_log(result),
        "timing_s": result.timing,
    }
    metrics["faults"] = fault_metrics(result)
    return metrics


def fault_log(result: RunResult) -> list[list]:
    """Every injected fault (source ``inject``) and everything the stack logged about faults and its
    reactions, in time order: ``[t [s], source, what]``."""
    injected = [] if result.injector is None else result.injector.events.entries
    entries = sorted([*injected, *result.snapshot.faults], key=lambda e: e[0])
    return [[round(t, 6), src, what] for t, src, what in entries]


def fault_metrics(result: RunResult) -> dict:
    """The outcome of the injected faults (:func:`robot.faults.outcome`) and, after a stop, ``stop_s``:
    how long [s] after the first fault the robot truly stood still (None without a stop)."""
    from robot.faults import outcome

    out = outcome(result.injector, fault_log(result), result.sim_time)
    out["stop_s"] = None
    tr = result.truth
    if out["reaction"] in ("stop", "latched stop") and len(tr):
        after = tr[:, 0] >= out["onset_s"] + out["reaction_s"] - 1e-9
        still = np.flatnonzero(after & (np.abs(tr[:, 4]) < STILL_SPEED))
        if len(still):
            out["stop_s"] = round(float(tr[still[0], 0] - out["onset_s"]), 6)
    return out


def metric_names() -> tuple[frozenset[str], tuple[str, ...]]:
    """The dotted names of every number :func:`score` returns (the leaves of the metrics of an empty run
    scored by the same code), and the prefixes whose tables have run-dependent keys (``run.timing_s``)."""
    import tempfile
    from types import SimpleNamespace

    empty = geojson.dumps(geojson.feature_collection([], LocalProjection(0.0, 0.0)))
    two = np.zeros((2, 5))
    snap = SimpleNamespace(path=two[:, :4], ekf_path=two[:, :4], slam=True, faults=())
    route = SimpleNamespace(points=np.array([[0.0, 0.0], [1.0, 0.0]]))
    stack = SimpleNamespace(done=False, patrol=SimpleNamespace(path=route))
    fake = SimpleNamespace(truth=two, snapshot=snap, stack=stack, sim_time=0.0, wall_time=1.0, timing={})
    fake.real_time_factor, fake.stopped_by, fake.injector = 0.0, "duration", None
    with tempfile.TemporaryDirectory() as tmp:
        for name in ("map.geojson", "gt.geojson"):
            (Path(tmp) / name).write_text(empty)
        metrics = score(Path(tmp) / "map.geojson", Path(tmp) / "gt.geojson", fake)
    open_tables = ("run.timing_s",)

    def leaves(node, prefix: str):
        for k, v in node.items():
            name = f"{prefix}{k}"
            if isinstance(v, dict) and name not in open_tables:
                yield from leaves(v, name + ".")
            else:
                yield name

    return frozenset(leaves(metrics, "")), open_tables


def run(
    sc: Scenario,
    out: str | Path,
    rerun: str | Path | None = None,
    progress=None,
    force: bool = False,
    snapshot_every: float = SNAPSHOT_EVERY,
) -> RunResult:
    """Run and write every output (map, ground truth, metrics, resolved scenario, picture, report) into
    ``out``, atomically, once the run is over; ``out`` must be new, empty or an earlier ``spr run``
    output (``force``: anything). Every ``snapshot_every`` [s] of sim time (0: never) the map and
    metrics so far go to ``<out>.partial`` (marked incomplete: ``run.complete`` false), which a finished
    run removes and a killed one leaves."""
    from sim.eval.report import map_png, report_markdown
    from sim.runs.outputs import write_snapshot
    from sim.world.groundtruth import groundtruth_text

    out = check_output_dir(out, "run", force)
    proj = LocalProjection(sc.origin.lat, sc.origin.lon)
    recorder = None
    if rerun is not None:
        from robot.recorder import RerunRecorder

        recorder = RerunRecorder(rerun, cameras=sc.stack.perception.cameras)

    def snapshot(partial: RunResult) -> None:
        files = _scored_files(partial, proj, groundtruth_text(partial.lot, proj))
        write_snapshot(out, "run", {k: v for k, v in files.items() if k != "metrics"})

    failed = []

    def on_error(t: float, partial: RunResult | None, err: Exception) -> None:
        failed.append(_failure(out, t, partial, err, proj, sc))

    try:
        result = simulate(
            sc,
            recorder,
            progress,
            snapshots=(snapshot_every, snapshot) if snapshot_every > 0 else None,
            on_error=on_error,
        )
    except Exception as err:
        if failed and not isinstance(err, ConfigError):  # bad input stays a one-line ConfigError
            raise failed[0] from err
        raise
    finally:
        if recorder is not None:
            recorder.close()
    lot = result.lot
    with output_dir(out, "run", force) as tmp:
        files = _scored_files(result, proj, groundtruth_text(lot, proj))
        result.metrics = files.pop("metrics")
        files.update({name: text.encode() for name, text in trajectory_files(result).items()})
        files["config.resolved.toml"] = dump_toml(sc).encode()
        title = f"spr run: {sc.name} (seed {sc.seed})"
        files["map.png"] = map_png(lot, result.snapshot, result.truth, title=title)
        files["report.md"] = report_markdown(sc, result.metrics, result).encode()
        for name, data in files.items():
            atomic_write_bytes(tmp / name, data)
        result.files = sorted(files)
    return result


def trajectory_files(result: RunResult) -> dict[str, str]:
    """TUM files of the run (:mod:`sim.eval.trajectory`): ``trajectory_true.tum`` (the ground truth, every
    ``TRUTH_DT``), ``trajectory_est.tum`` (the stack's pose at those times, which the ATE compares) and,
    with SLAM, ``trajectory_ekf.tum`` (the EKF's own dead reckoning, the ``dead_reckoning`` ATE's)."""
    from sim.eval.trajectory import resample, tum_text

    tr, snap = result.truth, result.snapshot
    files = {"trajectory_true.tum": tum_text(tr[:, 0], tr[:, 1:4], "ground truth: base_link in map")}
    ests = {"est": (snap.path, "the stack's estimate of base_link in map")}
    if snap.slam:
        ests["ekf"] = (snap.ekf_path, "the EKF alone (dead reckoning on odometry and IMU), base_link in map")
    for key, (path, what) in ests.items():
        t, xyyaw = resample(path[:, 0], path[:, 1:4], tr[:, 0])
        files[f"trajectory_{key}.tum"] = tum_text(t, xyyaw, f"{what}, at the ground truth's times")
    return files


def _failure(out: Path, t: float, partial: RunResult | None, err: Exception, proj: LocalProjection, sc):
    """The :class:`sim.runs.outputs.RunFailed` of a run that failed at sim time ``t`` [s] with ``err``,
    once ``<out>.partial`` holds what the run had (``partial``: map, ground truth, metrics so far when
    they can still be made) and ``run.json``: the failure, the faults logged until then."""
    from sim.runs.outputs import write_failure
    from sim.world.groundtruth import groundtruth_text

    files: dict[str, bytes] = {"config.resolved.toml": dump_toml(sc).encode()}
    summary: dict = {"sim_time_s": t}
    if partial is not None:
        summary["faults"] = fault_log(partial)
        try:
            scored = _scored_files(partial, proj, groundtruth_text(partial.lot, proj))
            scored.pop("metrics")
            files.update(scored)
        except Exception:  # the failure is what is reported; a map of what it had is a bonus
            pass
    files["run.json"] = json.dumps(summary).encode()
    return write_failure(out, "run", t, err, files)


def _scored_files(result: RunResult, proj: LocalProjection, groundtruth: str) -> dict:
    """``groundtruth.geojson``, ``map.geojson`` and ``metrics.json`` of ``result`` (bytes), and the
    metrics themselves (``"metrics"``)."""
    import tempfile

    files = {
        "groundtruth.geojson": groundtruth.encode(),
        "map.geojson": geojson.dumps(map_collection(result.snapshot, proj)).encode(),
    }
    with tempfile.TemporaryDirectory() as tmp:
        for name, data in files.items():
            (Path(tmp) / name).write_bytes(data)
        metrics = score(Path(tmp) / "map.geojson", Path(tmp) / "groundtruth.geojson", result)
    files["metrics.json"] = (json.dumps(metrics, indent=2, default=_json_default) + "\n").encode()
    files["metrics"] = metrics
    return files


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")
