"""Pipelined perception (``stack.perception.workers = 2``): the frames of a short tiny-lot patrol fed to a
pipelined stack give the same map every time and the serial stack's map at the end, each frame's
results landing exactly one perception period after the frame; an injected perception error degrades
the robot and is logged as in the serial stack (one period later); the worker thread ends with the run,
also when the loop raises."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from mapping import geojson
from mapping.geo import LocalProjection
from robot.config import validate
from robot.faults import FaultConfig, FaultInjector, inject_into_stack
from robot.hal import ActuatorCommand
from robot.runner import run_stack
from robot.stack import Stack, map_collection

pytestmark = pytest.mark.slow  # a short patrol of the tiny lot (about 10 s of CPU) feeds every test

SHORT = {"duration_s": 8.0, "stack.perception.segmenter": "classical"}


def _workers(sc, workers: int):
    perception = sc.stack.perception.model_copy(update={"workers": workers})
    return sc.model_copy(update={"stack": sc.stack.model_copy(update={"perception": perception})})


@pytest.fixture(scope="module")
def patrol():
    """A short serial closed-loop patrol of the tiny lot and every frame its stack got."""
    from sim.runs.patrol import simulate
    from sim.scenario import load_scenario, resolve_path

    sc = load_scenario(resolve_path("tiny"), SHORT)
    frames = []
    res = simulate(sc, frame_hook=frames.append)
    assert sum(1 for f in frames if f.cameras) >= 20 and res.snapshot.spots  # something to map
    return sc, res, frames


def _stack(patrol, workers: int) -> Stack:
    sc, res, _ = patrol
    sc = _workers(sc, workers)
    return Stack(sc.robot, sc.stack, res.lot.route, (sc.origin.lat, sc.origin.lon), res.lot.start)


def _feed(stack: Stack, frames, injector=None) -> Stack:
    for f in frames:
        if injector is not None:
            injector.tick(f.stamp)
        stack.step(f)
    stack.close()
    return stack


def _map(patrol, stack_or_snapshot) -> str:
    sc = patrol[0]
    snap = stack_or_snapshot.snapshot() if isinstance(stack_or_snapshot, Stack) else stack_or_snapshot
    return geojson.dumps(map_collection(snap, LocalProjection(sc.origin.lat, sc.origin.lon)))


def _workers_alive() -> list[str]:
    return [t.name for t in threading.enumerate() if t.name.startswith("spr-perception")]


@pytest.fixture(scope="module")
def pipelined(patrol):
    return _feed(_stack(patrol, 2), patrol[2])


def test_pipelined_perception_gives_the_same_map_every_time(patrol, pipelined):
    again = _feed(_stack(patrol, 2), patrol[2])
    assert _map(patrol, again) == _map(patrol, pipelined)
    assert again.perception_frames == pipelined.perception_frames > 0
    assert not _workers_alive()


def test_pipelined_perception_ends_with_the_serial_map(patrol, pipelined):
    _, res, _ = patrol
    serial, snap = res.snapshot, pipelined.snapshot()
    # the same (result, pose) updates in the same order, only later: the same spots and occupancy ...
    assert len(snap.spots) == len(serial.spots) > 0
    assert snap.occupied == serial.occupied
    assert len(snap.segments) == len(serial.segments)
    # ... and, once the last frame is in (close), the very same map
    assert _map(patrol, snap) == _map(patrol, serial)
    assert pipelined.perception_frames == res.stack.perception_frames
    # the loop's time on perception is its wait for the worker; the worker's own time is a sub-stage
    timing = pipelined.timing.seconds
    assert "perception" not in timing and {"perception wait", "perception.worker"} <= set(timing)


def test_a_frames_results_land_one_perception_period_later(patrol):
    frames = patrol[2]
    first = next(i for i, f in enumerate(frames) if f.cameras)
    period = 1.0 / patrol[0].stack.perception.rate_hz
    due = frames[first].stamp + period
    serial, piped = _stack(patrol, 1), _stack(patrol, 2)
    try:
        for f in frames[: first + int(2 * period / (frames[1].stamp - frames[0].stamp))]:
            serial.step(f)
            piped.step(f)
            if f.stamp < frames[first].stamp:
                continue
            assert serial.perception_frames == len(frames[first].cameras)
            if f.stamp < due - 1e-9:
                assert piped.perception_frames == 0 and len(piped.line_map) == 0
            else:
                assert piped.perception_frames == serial.perception_frames
    finally:
        piped.close()
    assert not _workers_alive()


def _fault_log(patrol, workers: int, ticks: int):
    fault = validate(FaultConfig, {"what": "perception_error", "start_s": 1.0, "duration_s": 1.5}, "t")
    injector = FaultInjector([fault], np.random.default_rng(0))
    stack = _stack(patrol, workers)
    inject_into_stack(stack, injector)
    _feed(stack, patrol[2][:ticks], injector)
    return [e for e in stack.faults.entries if e[1] == "perception"], stack


def test_a_perception_error_while_pipelined_degrades_and_is_logged_as_in_the_serial_stack(patrol):
    frames = patrol[2]
    ticks = next(i for i, f in enumerate(frames) if f.stamp >= frames[0].stamp + 3.5)
    serial, s_stack = _fault_log(patrol, 1, ticks)
    piped, p_stack = _fault_log(patrol, 2, ticks)
    assert [e[2] for e in serial] == ["failing: InjectedFault: injected perception error", "working again"]
    assert [e[2] for e in piped] == [e[2] for e in serial]
    period = 1.0 / patrol[0].stack.perception.rate_hz
    dt = frames[1].stamp - frames[0].stamp
    for (ts, *_), (tp, *_) in zip(serial, piped):  # reported when the frame's results are due
        assert ts + period - 1e-9 <= tp < ts + period + dt - 1e-9
    assert p_stack.perception_frames == s_stack.perception_frames  # the same frames failed
    assert _map(patrol, p_stack) == _map(patrol, s_stack)
    assert not _workers_alive()


class _FramesRobot:
    """Plays recorded frames tick by tick; raises ``error`` when frame ``fail_at`` is read."""

    def __init__(self, frames, fail_at: int | None = None, error: BaseException | None = None) -> None:
        self.frames, self.fail_at, self.error = frames, fail_at, error
        self.i = 0
        self.sent = []

    def clock(self) -> float:
        return self.frames[min(self.i, len(self.frames) - 1)].stamp

    def read(self):
        if self.i == self.fail_at:
            raise self.error
        return self.frames[self.i]

    def send(self, cmd) -> None:
        self.sent.append(cmd)

    def sleep_until(self, t: float) -> None:
        self.i += 1

    @property
    def finished(self) -> bool:
        return self.i >= len(self.frames) - 1


def test_the_worker_ends_with_the_loop_also_when_the_loop_raises(patrol):
    frames = patrol[2]
    n = next(i for i, f in enumerate(frames) if f.stamp >= frames[0].stamp + 1.5)
    dt = frames[1].stamp - frames[0].stamp
    stack = _stack(patrol, 2)
    with pytest.raises(RuntimeError, match="bus error"):
        run_stack(_FramesRobot(frames, n, RuntimeError("bus error")), stack, dt, until_patrol_done=False)
    assert stack.perception_frames > 0 and not _workers_alive()
    # an interrupt stops the robot, and the frame the worker still has goes into the map
    serial, piped = _stack(patrol, 1), _stack(patrol, 2)
    robot = _FramesRobot(frames, n, KeyboardInterrupt())
    assert run_stack(robot, piped, dt, until_patrol_done=False).stopped_by == "interrupted"
    assert robot.sent[-1].drive_mode == ActuatorCommand.stop(0.0).drive_mode
    assert not _workers_alive()
    for f in frames[:n]:
        serial.step(f)
    assert piped.perception_frames == serial.perception_frames
    assert _map(patrol, piped) == _map(patrol, serial)


def test_a_pipelined_patrol_that_fails_part_way_leaves_no_worker(patrol):
    from sim.runs.patrol import simulate

    sc = _workers(patrol[0].model_copy(update={"duration_s": 3.0}), 2)
    start = patrol[2][0].stamp

    def boom(frame, stack):
        if frame.stamp >= start + 1.0:
            assert stack._executor is not None  # the worker is running
            raise RuntimeError("after-step failure")

    with pytest.raises(RuntimeError, match="after-step failure"):
        simulate(sc, after_step=boom)
    assert not _workers_alive()
