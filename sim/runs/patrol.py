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
from robot.config import dump_toml
from robot.recorder import NullRecorder
from robot.stack import Stack, StackSnapshot, map_collection
from sim.runs.outputs import atomic_write_bytes, atomic_write_text, check_output_dir, output_dir
from sim.scenario import Scenario
from sim.timing import substeps

PHYSICS_DT = 0.001  # [s] the LRF (40 Hz), steering loop (250 Hz) and VESC telemetry (100 Hz) share 1 ms
TRUTH_DT = 0.05  # [s] ground-truth trajectory sampling for scoring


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

    @property
    def real_time_factor(self) -> float:
        return self.sim_time / self.wall_time if self.wall_time > 0 else math.inf


def simulate(
    scenario: Scenario,
    recorder=None,
    progress=None,
    frame_hook=None,
    lot=None,
    seed_offset=None,
    after_step=None,
) -> RunResult:
    """Run the patrol; ``progress(fraction, sim_t)`` is called now and then; ``frame_hook(frame)``, if
    given, sees every SensorFrame the stack gets (``spr record`` writes them to a log);
    ``after_step(frame, stack)`` runs after each stack tick. ``lot``: patrol this lot (e.g. one patrol of
    a timeline) instead of the scenario's; ``seed_offset`` gives its sensors their own noise."""
    from sim.backend import SimRobot
    from sim.sensors.factory import make_sensors
    from sim.world.build import build_world

    cfg = scenario.robot
    dt = cfg.control.dt
    substeps(dt, PHYSICS_DT, "robot.control.dt")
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
    sensors = make_sensors(model, cfg, sensor_rng)
    robot = SimRobot(
        model,
        cfg,
        backend_rng,
        origin=(scenario.origin.lat, scenario.origin.lon),
        physics_dt=PHYSICS_DT,
        sensors=sensors,
    )
    robot.set_pose(lot.start)
    stack = Stack(cfg, scenario.stack, lot.route, (scenario.origin.lat, scenario.origin.lon), lot.start, rec)
    truth: list[tuple[float, float, float, float, float]] = []
    wall0 = time.perf_counter()
    physics = 0.0
    t0 = t = robot.clock()
    ticks = 0
    next_truth = t
    next_progress = t
    try:
        while not stack.done and t < scenario.duration_s:
            frame = robot.read()
            if frame_hook is not None:
                frame_hook(frame)
            cmd = stack.step(frame)
            if after_step is not None:
                after_step(frame, stack)
            robot.send(cmd)
            ticks += 1
            t = t0 + ticks * dt  # not a running sum: that drifts off the physics-step grid
            p0 = time.perf_counter()
            robot.sleep_until(t)
            physics += time.perf_counter() - p0
            if t >= next_truth - 1e-9:
                gt = robot.ground_truth()
                truth.append((gt.stamp, gt.pose.x, gt.pose.y, gt.pose.yaw, gt.speed))
                with stack.recording():
                    rec.set_time(gt.stamp)  # the true pose of now, one tick after the stack's last
                    rec.log_pose("true", gt.pose)
                next_truth += TRUTH_DT
            if progress is not None and t >= next_progress:
                progress(stack.patrol.progress().fraction, t)
                next_progress += 1.0
    finally:
        robot.close()
    wall = time.perf_counter() - wall0
    snap = stack.snapshot()
    timing = {"physics+sensors": physics, **stack.timing.seconds}
    truth_arr = np.asarray(truth, float).reshape(-1, 5)
    return RunResult(lot, stack, snap, truth_arr, t, wall, timing)


def score(map_path: Path, gt_path: Path, result: RunResult) -> dict:
    """§12 metrics: markings/spots/occupancy from the two files, plus localisation and control."""
    from sim.eval.metrics import control_metrics, localisation_metrics, score_files

    metrics = score_files(map_path, gt_path)
    tr, path = result.truth, result.snapshot.path
    if len(tr) and len(path):
        loc = {"stack": localisation_metrics(tr[:, 1:4], path[:, 1:4], t_true=tr[:, 0], t_est=path[:, 0])}
        ekf = result.snapshot.ekf_path
        if result.snapshot.slam and len(ekf):
            # with SLAM the EKF fuses odometry and IMU only: the dead-reckoning baseline of DESIGN.md §12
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
        "faults": [list(f) for f in result.snapshot.faults],
        "timing_s": result.timing,
    }
    return metrics


def run(sc: Scenario, out: str | Path, rerun: str | Path | None = None, progress=None) -> RunResult:
    """Run and write every output (docs/architecture.md, Outputs) into ``out`` (atomically)."""
    from sim.eval.report import map_png, report_markdown
    from sim.world.groundtruth import groundtruth_text

    out = check_output_dir(out)
    proj = LocalProjection(sc.origin.lat, sc.origin.lon)
    recorder = None
    if rerun is not None:
        from robot.recorder import RerunRecorder

        recorder = RerunRecorder(rerun, cameras=sc.stack.perception.cameras)
    try:
        result = simulate(sc, recorder, progress)
    finally:
        if recorder is not None:
            recorder.close()
    lot = result.lot
    with output_dir(out) as tmp:
        atomic_write_text(tmp / "groundtruth.geojson", groundtruth_text(lot, proj))
        atomic_write_text(tmp / "map.geojson", geojson.dumps(map_collection(result.snapshot, proj)))
        metrics = score(tmp / "map.geojson", tmp / "groundtruth.geojson", result)
        result.metrics = metrics
        atomic_write_text(tmp / "metrics.json", json.dumps(metrics, indent=2, default=_json_default) + "\n")
        for name, text in trajectory_files(result).items():
            atomic_write_text(tmp / name, text)
        atomic_write_text(tmp / "config.resolved.toml", dump_toml(sc))
        title = f"spr run: {sc.name} (seed {sc.seed})"
        atomic_write_bytes(tmp / "map.png", map_png(lot, result.snapshot, result.truth, title=title))
        atomic_write_text(tmp / "report.md", report_markdown(sc, metrics, result))
        result.files = sorted(p.name for p in tmp.iterdir())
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


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")
