"""Sensor health: which readings of a frame can be used, and which sensors the robot has lost.

:class:`SensorMonitor` screens every :class:`SensorFrame` before the stack uses it. A reading is dropped
from the frame (as if it had not arrived) when it is

* **invalid**: a non-finite value (IMU, GNSS, encoders, odometry), a scan with no return in range (a
  blind LiDAR or LRF), a GNSS message without a fix;
* **frozen**: bit-identical to the same sensor's previous reading ``frozen_readings`` times in a row
  while the robot moves (a real sensor's noise never repeats; a stuck driver or buffer does); for the
  drive encoder, counts that stand still while it reports the motor turning.

A sensor is **lost** when no usable reading has come for its timeout: the requirement's own timeout if it
has one, else ``missed_periods`` times the interval its readings came at so far (at least
``min_timeout``). Sensors required from the start are lost after that long without a first reading;
the others are watched from their first reading on. It is **back** with its next usable reading. A
sensor that is not lost but misses more than ``max_gap_share`` of its readings over ``window`` [s]
(at least ``GAP_WINDOW_PERIODS`` of its usual period: the mean of its recent intervals that are not
gaps themselves) has **gaps**. Each change is
logged with its time and reason in the :class:`robot.hal.FaultLog`; what to do about it is the safety
layer's (:class:`robot.safety.SafetyLayer`, by each requirement's ``on_loss``; gaps are only logged).
"""

from __future__ import annotations

import dataclasses
import math
import zlib
from collections import deque
from dataclasses import dataclass
from typing import Literal

import numpy as np

from robot.hal import FaultLog, LaserScan, SensorFrame

GAP_WINDOW_PERIODS = 10  # a gap window holds at least this many of the sensor's periods

OnLoss = Literal["stop", "latch", "degrade", "log"]
"""what losing a sensor brings: a stop while it is lost, a latched stop, a degraded mode, a log line"""

FIELDS = ("lidar", "lrf", "drive", "steering", "imu", "gnss", "odom")


@dataclass(frozen=True)
class Requirement:
    """A sensor the stack relies on: ``sensor`` (a :class:`SensorFrame` field, or ``camera:<name>``),
    what it is for, what its loss brings, its timeout [s] (None: from its readings' interval) and whether
    it must report from the first tick."""

    sensor: str
    purpose: str
    on_loss: OnLoss
    timeout: float | None = None
    from_start: bool = False


@dataclass(frozen=True)
class HealthConfig:
    """Thresholds of :class:`SensorMonitor` (from ``[stack.safety]``)."""

    missed_periods: int = 10
    min_timeout: float = 0.1
    frozen_readings: int = 3
    moving_speed: float = 0.1  # [m/s] above this the robot moves (frozen readings count)
    min_returns: int = 1  # a scan needs this many returns in range
    first_timeout: float = 1.0  # [s] silence after a first reading, before an interval is known
    window: float = 2.0  # [s] readings are counted over this long for gaps
    max_gap_share: float = 0.2  # more readings than this share missing in a window: gaps


class _Track:
    __slots__ = (
        "count",
        "first",
        "gappy",
        "gaps",
        "interval",
        "last",
        "lost",
        "lost_at",
        "period",
        "same",
        "signature",
        "why",
        "window_start",
    )

    def __init__(self) -> None:
        self.gaps: deque[float] = deque(maxlen=50)  # recent intervals of a healthy sensor [s]
        self.window_start: float | None = None
        self.count = 0  # usable readings since window_start
        self.period: float | None = None  # [s] the usual period, estimated once per gap window
        self.gappy = False
        self.first: float | None = None
        self.last: float | None = None  # last usable reading [s]
        self.interval: float | None = None  # running mean of the interval between usable readings [s]
        self.lost = False
        self.lost_at = 0.0
        self.why = ""  # why the last reading was dropped
        self.same = 0  # readings in a row identical to the one before
        self.signature: object = None


def _finite(*values) -> bool:
    return all(math.isfinite(float(v)) for v in values)


def _scan_problem(scan: LaserScan, min_returns: int) -> str:
    r = np.asarray(scan.ranges, dtype=float)
    ok = np.isfinite(r) & (r >= scan.range_min) & (r <= scan.range_max)
    return "" if np.count_nonzero(ok) >= min_returns else "no return in range"


def _problem(name: str, reading) -> str:
    """Why ``reading`` of frame field ``name`` cannot be used ('' when it can)."""
    if name == "imu":
        return "" if _finite(*reading.gyro, *reading.accel) else "non-finite values"
    if name == "gnss":
        if not _finite(reading.lat, reading.lon, reading.std_m):
            return "non-finite values"
        return "" if reading.quality > 0 else "no fix"
    if name == "drive":
        return "" if _finite(reading.rpm) else "non-finite values"
    if name == "steering":
        return "" if _finite(reading.angle) else "non-finite values"
    if name == "odom":
        return "" if _finite(reading.v, reading.yaw_rate) else "non-finite values"
    return ""


def _signature(name: str, reading) -> object:
    """What stays equal when a sensor repeats itself."""
    if name in ("lidar", "lrf"):
        return zlib.crc32(np.ascontiguousarray(reading.ranges).tobytes())
    if name == "camera":
        return zlib.crc32(np.ascontiguousarray(reading.image).tobytes())
    if name == "imu":
        return (tuple(reading.gyro), tuple(reading.accel))
    if name == "gnss":
        return (reading.lat, reading.lon)
    if name == "drive":
        return (reading.position_counts, reading.rpm)
    if name == "odom":
        return (reading.v, reading.yaw_rate)
    return None


class SensorMonitor:
    """Screens frames and tracks the sensors of ``requirements`` (see the module doc)."""

    def __init__(self, requirements, config: HealthConfig = HealthConfig(), log: FaultLog | None = None):
        self.requirements = {r.sensor: r for r in requirements}
        self.config = config
        self.log = log if log is not None else FaultLog()
        self._tracks: dict[str, _Track] = {name: _Track() for name in self.requirements}
        self._start: float | None = None
        self.dropped: dict[str, int] = {}

    # ------------------------------------------------------------------ queries
    def lost(self, on_loss: OnLoss | None = None) -> list[Requirement]:
        """The requirements whose sensor is lost now (of one ``on_loss`` kind, or all)."""
        return [
            r
            for name, r in self.requirements.items()
            if self._tracks[name].lost and (on_loss is None or r.on_loss == on_loss)
        ]

    def lost_for(self, sensor: str) -> float:
        """[s] how long ``sensor`` has been lost at the last screened frame (0 when it is not)."""
        t = self._tracks.get(sensor)
        return 0.0 if t is None or not t.lost or t.last is None else t.lost_at - t.last

    # ------------------------------------------------------------------ per frame
    def screen(self, frame: SensorFrame, now: float, speed: float = 0.0) -> SensorFrame:
        """``frame`` without its unusable readings; updates which sensors are lost (logged). ``speed``
        [m/s]: the robot's measured speed (frozen readings count only while it moves)."""
        if self._start is None:
            self._start = now
        moving = abs(speed) > self.config.moving_speed
        drop: dict[str, None] = {}
        for name in FIELDS:
            reading = getattr(frame, name)
            if reading is None:
                continue
            if not self._usable(name, name, reading, moving, now):
                drop[name] = None
        cameras = tuple(
            c for c in frame.cameras if self._usable(f"camera:{c.name}", "camera", c, moving, now)
        )
        for name, track in self._tracks.items():
            self._check_timeout(name, track, now)
        if not drop and len(cameras) == len(frame.cameras):
            return frame
        return dataclasses.replace(frame, cameras=cameras, **drop)

    def _usable(self, key: str, kind: str, reading, moving: bool, now: float) -> bool:
        why = (
            _scan_problem(reading, self.config.min_returns)
            if kind in ("lidar", "lrf")
            else _problem(kind, reading)
        )
        track = self._tracks.get(key)
        if not why:
            sig = _signature(kind, reading)
            if track is not None and sig is not None and sig == track.signature:
                track.same += 1
            elif track is not None:
                track.same, track.signature = 0, sig
            frozen_drive = kind == "drive" and track is not None and track.same > 0 and abs(reading.rpm) > 1.0
            if track is not None and moving and track.same >= self.config.frozen_readings:
                why = f"frozen: the same reading {track.same + 1} times in a row"
            elif frozen_drive and track.same >= self.config.frozen_readings:
                why = f"frozen: counts stand still at {reading.rpm:.0f} rpm"
        if why:
            self.dropped[key] = self.dropped.get(key, 0) + 1
            if track is not None:
                track.why = why
            return False
        if track is not None:
            self._seen(key, track, now)
        return True

    def _seen(self, key: str, track: _Track, now: float) -> None:
        if track.last is not None and now > track.last:
            gap = now - track.last
            if not track.lost:  # intervals of a healthy sensor only: a blackout is not its period
                track.interval = gap if track.interval is None else 0.9 * track.interval + 0.1 * gap
                track.gaps.append(gap)
        track.count += 1
        if track.lost:
            since = track.last if track.last is not None else self._start
            self.log.add(now, key, f"back after {now - since:.2f} s")
            track.lost = False
        if track.first is None:
            track.first = now
        track.last = now
        track.why = ""

    def timeout(self, key: str) -> float:
        """[s] silence after which ``key`` is lost."""
        r, t, c = self.requirements[key], self._tracks[key], self.config
        if r.timeout is not None:
            return r.timeout
        if t.interval is None:
            return c.first_timeout
        return max(c.missed_periods * t.interval, c.min_timeout)

    def _check_gaps(self, key: str, track: _Track, now: float) -> None:
        """Log when a sensor starts and stops missing more than ``max_gap_share`` of its readings."""
        c = self.config
        if track.first is None or track.lost:
            track.window_start, track.count, track.period = None, 0, None
            return
        if track.window_start is None:
            track.window_start, track.count = now, 0
            return
        span = now - track.window_start
        if span < c.window or len(track.gaps) < 10:
            return
        if track.period is None:
            # the usual period: the mean of the recent intervals up to 1.5 times their 10th percentile
            # (a missing reading doubles an interval; a 10 ms sensor seen on a 4 ms tick gives 8, 12 ms)
            g = np.asarray(track.gaps)
            track.period = float(g[g <= 1.5 * np.percentile(g, 10)].mean())
        period = track.period
        if period <= 0.0 or span < GAP_WINDOW_PERIODS * period:
            return
        expected = span / period  # the window's edges fall between readings: half a reading's slack
        share = max(0.0, expected - track.count - 0.5) / expected
        if share > c.max_gap_share and not track.gappy:
            track.gappy = True
            self.log.add(now, key, f"gaps: {share:.0%} of its readings missing over the last {span:.1f} s")
        elif track.gappy and share < c.max_gap_share / 2:
            track.gappy = False
            self.log.add(now, key, "readings regular again")
        track.window_start, track.count, track.period = now, 0, None

    def _check_timeout(self, key: str, track: _Track, now: float) -> None:
        self._check_gaps(key, track, now)
        if track.lost:
            return
        r = self.requirements[key]
        since = track.last
        if since is None:
            if not r.from_start:
                return
            since = self._start
        limit = self.timeout(key)
        if now - since < limit - 1e-9:
            return
        track.lost, track.lost_at = True, now
        what = "no reading yet" if track.last is None else f"no usable reading for {now - since:.2f} s"
        last = f" (last dropped: {track.why})" if track.why else ""
        self.log.add(now, key, f"lost: {what}{last}; needed for {r.purpose}")


class SteeringResponse:
    """What a healthy steering servo does with its set-point, and how far the measured angle is from it.

    The servo is the steering loop's PID (proportional gain ``kp`` [PWM/rad], PWM within ±``u_max``)
    driving the DC motor through the rack: at PWM ``u`` the motor turns the steering at
    ω = ω_full·u, where ω_full = T_s / (T_s/ω_nl + b) [rad/s] is the rate at full PWM against the
    linkage's viscous damping b (T_s the stall torque, ω_nl the no-load rate; the motor's own time
    constant, J/(T_s/ω_nl + b), is a few milliseconds and left out). So for small errors the angle
    follows its set-point δ_sp as a first-order lag, δ' = (δ_sp − δ)/τ with τ = 1/(kp·ω_full), and for
    errors beyond u_max/kp the PWM saturates and the angle slews at u_max·ω_full.

    A servo within spec is that one or slower, down to ``slowest`` times it (τ and the slew scaled: a
    weaker motor, a low battery, a stiffer linkage). :meth:`update` keeps the band of the angles such a
    servo can have on the set-point the loop was given: its upper edge rises like the nominal servo and
    falls like the slowest, its lower edge the other way round (so the band holds every servo in spec,
    whatever its speed). The residual is how far the measured angle lies outside the band on the side
    away from the set-point [rad]: zero for any servo in spec, growing as a stuck or disconnected
    encoder stays where it froze while the set-point moves on. An angle beyond the band towards the
    set-point is a servo faster than nominal; past the set-point in the direction of the last move it
    is the loop's overshoot and counts only beyond ``overshoot`` times that move.
    """

    def __init__(
        self, omega_full: float, kp: float, u_max: float = 1.0, slowest: float = 0.5, overshoot: float = 0.0
    ) -> None:
        if not (omega_full > 0.0 and kp > 0.0 and u_max > 0.0 and 0.0 < slowest <= 1.0):
            raise ValueError(
                f"a steering response needs omega_full, kp, u_max > 0 and 0 < slowest <= 1, got "
                f"{omega_full}, {kp}, {u_max}, {slowest}"
            )
        self.tau = 1.0 / (kp * omega_full)  # [s] the small-error lag of the nominal servo
        self.rate = u_max * omega_full  # [rad/s] its slew rate at saturated PWM
        self.slowest = slowest
        self.overshoot = overshoot  # the overshoot a healthy loop may show, a share of the move
        self.reset()

    @classmethod
    def of(cls, cfg, slowest: float = 0.5, overshoot: float = 0.0) -> SteeringResponse:
        """The response of the servo ``cfg`` (a :class:`robot.config.RobotConfig`) defines: its steering
        motor and the steering loop's gains."""
        st, pid = cfg.steering, cfg.control.steering
        w_nl = math.radians(st.max_rate_deg_s)
        omega_full = st.motor_stall_torque / (st.motor_stall_torque / w_nl + st.damping)
        u_max = min(max(abs(pid.out_min), abs(pid.out_max)), 1.0)
        return cls(omega_full, pid.kp, u_max, slowest, overshoot)

    def reset(self) -> None:
        """Forget the state: the next :meth:`update` starts the band at the measured angle."""
        self._lo: float | None = None  # [rad] the lowest angle a servo in spec can have now
        self._hi: float | None = None  # [rad] the highest
        self._nominal = 0.0  # [rad] the nominal servo's angle (the direction and start of a move)
        self._dir = 0.0  # the direction the nominal servo last moved in (+1, -1; 0 before it moved)
        self._turned = 0.0  # [rad] where it last turned (the start of the move)
        self._sp = 0.0
        self._t: float | None = None

    @property
    def band(self) -> tuple[float, float] | None:
        """[rad] the angles a servo in spec can have now (None before a first angle)."""
        if self._lo is None or self._hi is None:
            return None
        return self._lo, self._hi

    def _step(self, angle: float, dt: float, speed: float) -> float:
        tau, rate = self.tau / speed, self.rate * speed
        move = (self._sp - angle) * -math.expm1(-dt / tau)
        return angle + min(max(move, -rate * dt), rate * dt)

    def update(self, now: float, measured: float | None, setpoint: float) -> float:
        """Advance the band to ``now`` [s] on the set-point given at the previous call, compare with
        ``measured`` [rad] (None: no reading this tick) and take ``setpoint`` [rad] for the next
        interval. Returns the residual [rad] (0 without a reading)."""
        if self._lo is None or self._hi is None or self._t is None:
            if measured is not None:
                self._lo = self._hi = self._nominal = float(measured)
                self._t = float(now)
            self._sp = float(setpoint) if math.isfinite(setpoint) else 0.0
            return 0.0
        dt = max(float(now) - self._t, 0.0)
        sp = self._sp
        nominal = self._step(self._nominal, dt, 1.0)
        if abs(nominal - self._nominal) > 1e-9:
            way = math.copysign(1.0, nominal - self._nominal)
            if way != self._dir:
                self._dir, self._turned = way, self._nominal
        self._nominal = nominal
        self._hi = self._step(self._hi, dt, 1.0 if sp > self._hi else self.slowest)
        self._lo = self._step(self._lo, dt, 1.0 if sp < self._lo else self.slowest)
        self._t = float(now)
        self._sp = float(setpoint) if math.isfinite(setpoint) else 0.0
        if measured is None:
            return 0.0
        lo, hi = self._lo, self._hi
        allowed = self.overshoot * abs(sp - self._turned)
        if measured > hi:
            if sp > hi or (sp >= lo and self._dir > 0.0):  # towards or past the set-point
                return max(measured - max(sp, hi) - allowed, 0.0)
            return measured - hi  # behind: farther from the set-point than the slowest servo
        if measured < lo:
            if sp < lo or (sp <= hi and self._dir < 0.0):
                return max(min(sp, lo) - measured - allowed, 0.0)
            return lo - measured
        return 0.0
