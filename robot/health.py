"""Sensor health: which readings of a frame can be used, and which sensors the robot has lost.

:class:`SensorMonitor` screens every :class:`SensorFrame` before the stack uses it. A reading is dropped
from the frame (as if it had not arrived) when it is

* **invalid**: a non-finite value (IMU, GNSS, encoders, odometry), a scan with no return in range (a
  blind LiDAR or LRF), a GNSS message without a fix;
* **frozen**: bit-identical to the same sensor's previous reading ``frozen_readings`` times in a row
  while the robot moves (a real sensor's noise never repeats; a stuck driver or buffer does); for the
  drive encoder, counts that stand still while it reports the motor turning; for the steering encoder,
  as many repeats as its own dither makes unlikely (:func:`frozen_count`), moving or not: the dither
  does not need motion (an encoder declared without noise is not checked: its reading repeats whenever
  the wheel is still). A frozen sensor's loss counts from its last reading that changed: the repeats
  were stale too.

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
    what it is for, what its loss brings, its timeout [s] (None: from its readings' interval), whether
    it must report from the first tick, and after how many identical readings in a row it is frozen
    (None: ``HealthConfig.frozen_readings``; 0: never, as for a quantised reading that does not dither:
    see :func:`frozen_count`)."""

    sensor: str
    purpose: str
    on_loss: OnLoss
    timeout: float | None = None
    from_start: bool = False
    frozen_after: int | None = None


FROZEN_FALSE_ALARM = 1e-12
"""the chance that a healthy dithering reading repeats itself ``frozen_count`` times from a given reading
on (at 250 Hz: about one in fifty thousand days)"""


def frozen_count(noise_counts: float, false_alarm: float = FROZEN_FALSE_ALARM) -> int:
    """Identical readings in a row after which a quantised reading with white noise of ``noise_counts``
    [counts, RMS] before rounding is frozen (0: a reading without noise repeats whenever its value is
    still, so repeats say nothing).

    A still value rounds to its likeliest count with chance at most p = erf(0.5 / (σ √2)) (the value at a
    count's centre), so n repeats of any count have a chance of at most pⁿ: n is the least with
    pⁿ ≤ ``false_alarm``."""
    if noise_counts <= 0.0:
        return 0
    p = math.erf(0.5 / (noise_counts * math.sqrt(2.0)))
    if p >= 1.0 - 1e-15:
        return 0
    return max(1, math.ceil(math.log(false_alarm) / math.log(p)))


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
        "changed",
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
        "stale_since",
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
        self.changed = 0.0  # [s] when the reading last changed
        self.stale_since: float | None = None  # frozen: nothing new since then [s]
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
    if name == "steering":
        return (reading.raw_counts, reading.angle)
    return None


QUIET_WHEN_STILL = ("steering",)
"""quantised readings that repeat while their value is still: not frozen by default (``frozen_count``)"""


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
                track.same, track.signature, track.changed = 0, sig, now
            limit, needs_motion = self._frozen_rule(key, kind)
            frozen_drive = kind == "drive" and track is not None and track.same > 0 and abs(reading.rpm) > 1.0
            if track is not None and limit and (moving or not needs_motion) and track.same >= limit:
                why = f"frozen: the same reading {track.same + 1} times in a row"
            elif frozen_drive and track.same >= self.config.frozen_readings:
                why = f"frozen: counts stand still at {reading.rpm:.0f} rpm"
            if why and track.stale_since is None:  # the repeats were stale too: nothing new since
                track.stale_since = track.changed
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
        track.stale_since = None

    def _frozen_rule(self, key: str, kind: str) -> tuple[int, bool]:
        """Identical readings in a row after which ``key`` is frozen (0: never), and whether only while
        the robot moves: a requirement's own count comes from the reading's dither, which needs no
        motion; the default ``frozen_readings`` holds for readings that change as the robot moves."""
        r = self.requirements.get(key)
        if r is not None and r.frozen_after is not None:
            return r.frozen_after, False
        if kind in QUIET_WHEN_STILL:
            return 0, False
        return self.config.frozen_readings, True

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
        if since is not None and track.stale_since is not None:
            since = min(since, track.stale_since)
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
