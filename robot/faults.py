"""Fault injection: faults as data (``[[faults]]`` of a scenario or of ``robot.toml``), injected into any
backend and into the stack, so that what the robot does about them can be run and measured.

Each :class:`FaultConfig` says what fails, when (``start_s`` after the run's first tick) and for how long
(``duration_s``; omitted: to the end of the run):

=================  ======================================================================================
``what``           effect
=================  ======================================================================================
``blackout``       the ``sensor``'s readings stop arriving
``dropout``        each reading of the ``sensor`` is lost with probability ``rate``
``stuck``          the ``sensor`` repeats its last reading from before the fault (new time stamps)
``nan``            the ``sensor``'s values are NaN (scan ranges, IMU, GNSS position, encoder speed/angle)
``command_loss``   the set-points of the patrol driver stop reaching the safety layer
``perception_error``  the camera pipeline raises on every frame
``mapping_error``  the line map raises on every update
``cpu_stall``      one late tick: the control loop does not run for ``duration_s`` [s] (the robot keeps
                   its last command), then resumes at the time it is
=================  ======================================================================================

Sensors: ``camera`` (every camera, or only ``camera = "left"``), ``lidar``, ``lrf``, ``imu``, ``gnss``,
``drive`` (the drive encoder), ``steering`` (the steering encoder: steering-feedback loss), ``odom``.

:class:`FaultyRobot` wraps any :class:`robot.hal.Robot` (the sim's, a replay, the drivers) and applies the
sensor faults and the late tick; :func:`inject_into_stack` wraps the stack's camera pipelines, line map
and the set-point link of its safety layer for the faults inside the host. A :class:`FaultInjector`
holds the schedule (one seeded generator for the dropouts) and logs when each fault starts and ends.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np
from pydantic import Field, model_validator

from robot.config import Strict
from robot.hal import ActuatorCommand, FaultLog, SensorFrame

SENSOR_FAULTS = ("blackout", "dropout", "stuck", "nan")
HOST_FAULTS = ("command_loss", "perception_error", "mapping_error", "cpu_stall")
SENSORS = ("camera", "lidar", "lrf", "imu", "gnss", "drive", "steering", "odom")
MAX_STALL = 10.0
"""[s] the longest late tick that can be injected"""


class FaultConfig(Strict):
    """One injected fault: what, where, when and how long (see the module doc)."""

    what: Literal[
        "blackout",
        "dropout",
        "stuck",
        "nan",
        "command_loss",
        "perception_error",
        "mapping_error",
        "cpu_stall",
    ]
    sensor: Literal["camera", "lidar", "lrf", "imu", "gnss", "drive", "steering", "odom"] | None = Field(
        None, description="the sensor of a blackout, dropout, stuck or nan fault"
    )
    camera: str = Field("", description="sensor camera: only this camera (empty: every camera)")
    start_s: float = Field(ge=0.0, le=86400.0, description="[s] after the run's first tick")
    duration_s: float = Field(
        math.inf,
        gt=0.0,
        allow_inf_nan=True,
        description="[s] how long (omitted: to the end of the run); cpu_stall: how late the tick is",
    )
    rate: float = Field(0.5, gt=0.0, le=1.0, description="dropout: the share of readings lost")

    @model_validator(mode="after")
    def _consistent(self) -> FaultConfig:
        if math.isnan(self.duration_s):
            raise ValueError("duration_s must be a number")
        if self.what in SENSOR_FAULTS and self.sensor is None:
            raise ValueError(f"a {self.what} fault needs a sensor (one of {', '.join(SENSORS)})")
        if self.what in HOST_FAULTS and self.sensor is not None:
            raise ValueError(f"a {self.what} fault has no sensor (got {self.sensor!r})")
        if self.camera and self.sensor != "camera":
            raise ValueError(f"camera {self.camera!r} is only for sensor = 'camera'")
        if self.what == "nan" and self.sensor == "camera":
            raise ValueError("camera images have no NaN: use blackout or stuck")
        if self.what == "cpu_stall" and not self.duration_s <= MAX_STALL:
            raise ValueError(f"a cpu_stall needs duration_s of at most {MAX_STALL} s, got {self.duration_s}")
        return self

    def label(self) -> str:
        """A short name: ``lidar blackout``, ``camera left stuck``, ``command loss``."""
        where = f"{self.sensor} {self.camera}".strip() if self.sensor else ""
        return f"{where} {self.what.replace('_', ' ')}".strip()


def check_faults(
    faults: Sequence[FaultConfig], cameras: Sequence[str], duration_s: float | None = None
) -> None:
    """ValueError naming ``faults.<i>.<field>`` for a fault that could never happen in its run: on a camera
    the robot has no enabled camera of that name (``cameras``), or starting at or after the run's
    ``duration_s`` [s] (None: the run's length is not known beforehand)."""
    for i, f in enumerate(faults):
        if f.camera and f.camera not in cameras:
            raise ValueError(
                f"faults.{i}.camera: {f.camera!r} is not among the robot's enabled cameras {sorted(cameras)}"
            )
        if duration_s is not None and f.start_s >= duration_s:
            raise ValueError(
                f"faults.{i}.start_s: {f.start_s} s is not before the run's end"
                f" (duration_s = {duration_s} s): the fault would never happen"
            )


class InjectedFault(RuntimeError):
    """What an injected perception or mapping error raises."""


class FaultInjector:
    """The schedule of ``faults`` on the run's clock (from its first tick); ``rng`` draws the dropouts.
    ``events`` logs when each fault starts and ends (source ``inject``)."""

    def __init__(self, faults: Sequence[FaultConfig], rng: np.random.Generator) -> None:
        self.faults = tuple(faults)
        self.rng = rng
        self.events = FaultLog()
        self.t0: float | None = None
        self.now = 0.0
        self._state = [False] * len(self.faults)

    def window(self, f: FaultConfig) -> tuple[float, float]:
        """[s] on the run's clock: when ``f`` starts and ends."""
        t0 = self.t0 or 0.0
        return t0 + f.start_s, t0 + f.start_s + f.duration_s

    def active(self, f: FaultConfig, now: float | None = None) -> bool:
        if self.t0 is None:
            return False
        a, b = self.window(f)
        now = self.now if now is None else now
        return a - 1e-9 <= now < b - 1e-9

    def of(self, what: str, now: float | None = None) -> list[FaultConfig]:
        """The faults of kind ``what`` active now."""
        return [f for f in self.faults if f.what == what and self.active(f, now)]

    def tick(self, now: float) -> None:
        """Advance to ``now`` [s]: log the faults that started or ended."""
        if self.t0 is None:
            self.t0 = now
        self.now = now
        for i, f in enumerate(self.faults):
            on = self.active(f, now)
            if on and not self._state[i]:
                how = "" if math.isinf(f.duration_s) else f" for {f.duration_s:g} s"
                rate = f" ({f.rate:.0%} of readings)" if f.what == "dropout" else ""
                self.events.add(now, "inject", f"{f.label()}{rate}{how}")
            elif self._state[i] and not on and f.what != "cpu_stall":
                self.events.add(now, "inject", f"{f.label()} over")
            self._state[i] = on

    def stalled(self, i: int, now: float) -> None:
        """Log that the late tick ``faults[i]`` keeps the host away from ``now`` [s] on (it is never
        active at a tick: the host is away for all of it)."""
        f = self.faults[i]
        self.events.add(now, "inject", f"{f.label()} for {f.duration_s:g} s")
        self._state[i] = True

    def onset(self) -> float | None:
        """[s] when the first fault started (None before any did)."""
        starts = [t for t, _, cause in self.events.entries if not cause.endswith(" over")]
        return min(starts) if starts else None


# --------------------------------------------------------------------------------------------- sensors
def _nan_reading(name: str, r):
    nan = math.nan
    if name in ("lidar", "lrf"):
        return dataclasses.replace(r, ranges=np.full_like(np.asarray(r.ranges, dtype=np.float32), np.nan))
    if name == "imu":
        return dataclasses.replace(r, gyro=(nan, nan, nan), accel=(nan, nan, nan))
    if name == "gnss":
        return dataclasses.replace(r, lat=nan, lon=nan)
    if name == "drive":
        return dataclasses.replace(r, rpm=nan)
    if name == "steering":
        return dataclasses.replace(r, angle=nan)
    if name == "odom":
        return dataclasses.replace(r, v=nan, yaw_rate=nan)
    return r


class FaultyRobot:
    """``robot`` with the sensor faults and late ticks of ``injector`` applied (every other attribute is
    the wrapped robot's)."""

    def __init__(self, robot, injector: FaultInjector) -> None:
        self.robot = robot
        self.injector = injector
        self._last: dict[str, Any] = {}  # per sensor (or camera) the last reading before it got stuck
        self._frozen: dict[str, Any] = {}
        self._stalled: set[int] = set()
        self._resume = -math.inf

    def __getattr__(self, name: str):
        return getattr(self.robot, name)

    def clock(self) -> float:
        return self.robot.clock()

    def send(self, cmd: ActuatorCommand) -> None:
        self.robot.send(cmd)

    def close(self) -> None:
        self.robot.close()

    def sleep_until(self, t: float) -> None:
        """Advance to ``t``; a late tick (``cpu_stall``) starting by then keeps the host away for its
        duration: the robot runs on its last command meanwhile, and the ticks that were due run when the
        host is back, at the time it is back."""
        inj = self.injector
        for i, f in enumerate(inj.faults):
            if f.what == "cpu_stall" and i not in self._stalled and inj.t0 is not None:
                start = inj.window(f)[0]
                if start <= t + 1e-9:
                    self._stalled.add(i)
                    inj.stalled(i, t)
                    self._resume = max(self._resume, t + f.duration_s)
        if t <= self._resume + 1e-9:
            self.robot.sleep_until(self._resume)
            return
        self.robot.sleep_until(t)

    def read(self) -> SensorFrame:
        frame = self.robot.read()
        inj = self.injector
        inj.tick(frame.stamp)
        changes: dict[str, Any] = {}
        for name in ("lidar", "lrf", "drive", "steering", "imu", "gnss", "odom"):
            reading = getattr(frame, name)
            faults = [f for f in inj.faults if f.sensor == name and f.what in SENSOR_FAULTS and inj.active(f)]
            new = self._apply(name, reading, faults)
            if new is not reading:
                changes[name] = new
        cams = []
        for cam in frame.cameras:
            faults = [
                f
                for f in inj.faults
                if f.sensor == "camera"
                and f.camera in ("", cam.name)
                and f.what in SENSOR_FAULTS
                and inj.active(f)
            ]
            new = self._apply(f"camera:{cam.name}", cam, faults)
            if new is not None:
                cams.append(new)
        if len(cams) != len(frame.cameras) or any(a is not b for a, b in zip(cams, frame.cameras)):
            changes["cameras"] = tuple(cams)
        return dataclasses.replace(frame, **changes) if changes else frame

    def _apply(self, key: str, reading, faults: list[FaultConfig]):
        kinds = {f.what for f in faults}
        if reading is None:
            return None
        if "stuck" not in kinds:
            self._frozen.pop(key, None)
            self._last[key] = reading
        if "blackout" in kinds:
            return None
        if "dropout" in kinds:
            rate = max(f.rate for f in faults if f.what == "dropout")
            if self.injector.rng.random() < rate:
                return None
        if "stuck" in kinds:
            frozen = self._frozen.setdefault(key, self._last.get(key, reading))
            reading = dataclasses.replace(frozen, stamp=reading.stamp)
        if "nan" in kinds:
            reading = _nan_reading(key, reading)
        return reading


# --------------------------------------------------------------------------------------------- host
class _FailingStage:
    """``stage`` whose method ``method`` raises while a fault of kind ``what`` is active, at the time the
    method is looked up (the stack looks a camera's ``step`` up when it takes the frame, so a frame its
    perception worker processes later fails as the same frame does in the loop)."""

    def __init__(self, stage, injector: FaultInjector, what: str, method: str) -> None:
        self._stage, self._injector, self._what, self._method = stage, injector, what, method

    def __getattr__(self, name: str):
        attr = getattr(self._stage, name)
        if name != self._method:
            return attr
        now = self._injector.now

        def call(*args, **kwargs):
            if self._injector.of(self._what, now):
                raise InjectedFault(f"injected {self._what.replace('_', ' ')}")
            return attr(*args, **kwargs)

        return call


class _SetpointLink:
    """The stack's safety layer, with the set-points lost while a ``command_loss`` fault is active."""

    def __init__(self, safety, injector: FaultInjector) -> None:
        self._safety, self._injector = safety, injector

    def __getattr__(self, name: str):
        return getattr(self._safety, name)

    def setpoint(self, speed: float, steer: float, now: float) -> None:
        if not self._injector.of("command_loss", now):
            self._safety.setpoint(speed, steer, now)


def inject_into_stack(stack, injector: FaultInjector) -> None:
    """Wrap the parts of ``stack`` that the host faults hit: its camera pipelines (perception_error), its
    line map (mapping_error) and the link from its patrol driver to its safety layer (command_loss)."""
    kinds = {f.what for f in injector.faults}
    if "perception_error" in kinds:
        stack.pipelines = {
            n: _FailingStage(p, injector, "perception_error", "step") for n, p in stack.pipelines.items()
        }
    if "mapping_error" in kinds:
        stack.line_map = _FailingStage(stack.line_map, injector, "mapping_error", "update")
    if "command_loss" in kinds:
        stack.safety = _SetpointLink(stack.safety, injector)


def with_faults(robot, stack, faults: Sequence[FaultConfig], rng: np.random.Generator):
    """``robot`` wrapped in a :class:`FaultyRobot` and ``stack`` prepared (:func:`inject_into_stack`) for
    ``faults``; returns (robot, injector), the robot unchanged and None without faults."""
    if not faults:
        return robot, None
    injector = FaultInjector(faults, rng)
    inject_into_stack(stack, injector)
    return FaultyRobot(robot, injector), injector


# --------------------------------------------------------------------------------------------- outcome
REACTIONS = ("stop:", "sensor timeout:", "watchdog:", "degraded:", "obstacle stop:", "estop:")


def outcome(injector: FaultInjector | None, log: Sequence[tuple[float, str, str]], end: float) -> dict:
    """What the robot made of the injected faults: ``injected`` (count), ``onset_s`` (when the first
    started, on the run's clock) and the first reaction of the safety layer after it: ``reaction``
    (``stop``, ``latched stop``, ``degraded``; ``reported`` when the stack logged the fault but the
    safety layer did nothing; ``none``), ``reaction_s`` (its delay [s]), ``reason`` (its log line); and
    ``degraded_s`` [s], the time spent in the degraded mode up to ``end`` [s]."""
    onset = None if injector is None else injector.onset()
    out: dict[str, Any] = {
        "injected": 0 if injector is None else len(injector.faults),
        "onset_s": onset,
        "reaction": "none",
        "reaction_s": None,
        "reason": "",
        "degraded_s": round(_degraded_time(log, end), 6),
    }
    if onset is None:
        return out
    for t, src, cause in log:
        if src == "safety" and t >= onset - 1e-9 and cause.startswith(REACTIONS):
            kind = (
                "degraded"
                if cause.startswith("degraded:")
                else "latched stop"
                if cause.startswith(("sensor timeout:", "watchdog:", "estop:"))
                else "stop"
            )
            out.update(reaction=kind, reaction_s=round(t - onset, 6), reason=cause)
            break
    if out["reaction"] == "none":
        seen = [(t, src, c) for t, src, c in log if src not in ("inject", "safety") and t >= onset - 1e-9]
        if seen:
            t, src, cause = seen[0]
            out.update(reaction="reported", reaction_s=round(t - onset, 6), reason=f"{src}: {cause}")
    return out


def _degraded_time(log: Sequence[tuple[float, str, str]], end: float) -> float:
    total, since = 0.0, None
    for t, src, cause in log:
        if src != "safety":
            continue
        if cause.startswith("degraded:") and since is None:
            since = t
        elif cause.startswith("degraded mode over") and since is not None:
            total += t - since
            since = None
    return total if since is None else total + max(0.0, end - since)
