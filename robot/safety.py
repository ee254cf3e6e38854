"""The safety layer, the same on every backend.

It sits between the stack and the low-level loops, and again between the loops and ``Robot.send``:

    safety.setpoint(speed, steer, now)                  # a fresh set-point from the stack / teleop
    sp = safety.update(frame, now, path_ahead)          # filtered set-points for the low-level loops
    cmd = lowlevel.update(frame, sp.speed, sp.steer, now)
    robot.send(safety.filter(cmd))                      # the last gate before the hardware

What it enforces, each cause logged with time in a :class:`robot.hal.FaultLog` when it starts and ends:

- **e-stop** (``SensorFrame.estop_pressed`` or :meth:`SafetyLayer.estop`), latched until :meth:`reset`, as
  an IEC 60204-1 stop of ``estop_category``:

  - **0** (default, what the relays do in hardware): the relays open in the same tick
    (``ActuatorCommand.estop``, steering PWM zero). Nothing brakes a cut drive, so the robot coasts: 7.8 m
    from 1.5 m/s in the twin.
  - **1** (controlled stop): in the same tick the drive brakes at ``brake_current`` and the speed set-point
    is zero (steering still held by its loop); the relays open once the measured speed is below
    ``estop_stop_speed``, or after ``estop_brake_time`` whatever the encoder says. 0.37 m from 1.5 m/s.

  The category applies to the e-stops the stack handles (a teleop key, :meth:`SafetyLayer.estop`, a
  backend's ``estop_pressed``). On the SPR the hardware button opens the relays itself: category 0.
- **command watchdog**: no fresh set-point for ``control.watchdog_timeout`` [s] → speed set-point zero and
  regenerative braking; latched until :meth:`reset`.
- **sensor watchdog**: the drive or steering encoder silent for ``sensor_timeout`` [s] after it first
  reported → braking, latched (a loop without its encoder must not run).
- **speed limit**: set-points clipped to ±``control.max_speed``; measured overspeed beyond
  ``overspeed_margin`` → braking that tick.
- **LiDAR obstacle stop**: a horizontal-LiDAR return inside the corridor ahead (robot half-width plus a
  margin around the path ahead, or the arc of the current steering set-point) closer to the front bumper
  than the stopping distance v²/(2·brake_decel) + v·reaction_time + stop_margin → speed zero and braking;
  resumes when the zone has been clear for ``clear_time`` [s]. While stopped the zone is sized for the
  *requested* speed, so the robot does not creep back into the obstacle.

With the sensors it relies on given as :class:`robot.health.Requirement` s (the stack does), the layer
also screens every frame first (:meth:`SafetyLayer.screen`: unusable readings dropped, lost sensors
tracked by :class:`robot.health.SensorMonitor`) and reacts to what is lost, by each requirement's
``on_loss``:

- **stop**: a sensor a protection needs (the obstacle-stop LiDAR, lost after ``lidar_timeout`` [s])
  → speed zero and braking while it is lost; the robot drives on once it is back;
- **latch**: an encoder of the low-level loops (after ``sensor_timeout``) → the sensor watchdog's latched
  stop; the same when the steering does not respond (PWM at ``steer_check_pwm`` or more for
  ``steer_check_time`` [s] with the measured angle still: a stuck encoder);
- **degrade**: a sensor that localisation or mapping needs, or a failing stage (:meth:`degrade`) →
  **degraded mode**: set-points limited to ``degraded_speed``, with the reasons logged, until every cause
  is back (and ``degraded_hold`` [s] more, so that a flickering sensor does not toggle it).

A tick that comes ``late_tick`` [s] or more after the one before (the host stalled) is logged; one that
comes ``control.watchdog_timeout`` or more after it trips the command watchdog (braking, latched): for
that long no fresh set-point reached the drive, the same silence the watchdog stops the robot for. The
watchdog runs on the host, so the stop begins when the host is back; during the stall the drive keeps
its last command.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import Field

from robot.config import RobotConfig, Strict
from robot.hal import ActuatorCommand, DriveMode, FaultLog, LaserScan, SensorFrame
from robot.health import HealthConfig, Requirement, SensorMonitor
from robot.kinematics import clamp, speed_from_rpm

__all__ = [
    "SafeSetpoints",
    "SafetyConfig",
    "SafetyLayer",
    "SafetyState",
    "scan_points_base",
]


class SafetyConfig(Strict):
    brake_decel: float = Field(
        1.5, gt=0.0, description="[m/s²] deceleration assumed for the stopping distance"
    )
    reaction_time: float = Field(0.2, ge=0.0, description="[s] detection + actuation delay")
    stop_margin: float = Field(0.5, ge=0.0, description="[m] clearance left in front of the bumper")
    corridor_margin: float = Field(0.15, ge=0.0, description="[m] added to the robot half-width")
    clear_time: float = Field(0.5, ge=0.0, description="[s] zone clear this long before resuming")
    min_points: int = Field(2, ge=1, description="returns needed inside the zone (rejects lone noise)")
    brake_current: float | None = Field(
        None,
        gt=0.0,
        description="[A] braking current; default the speed loop's braking limit, -control.speed.out_min",
    )
    sensor_timeout: float = Field(0.5, gt=0.0, description="[s] encoder silence -> fault")
    overspeed_margin: float = Field(0.5, ge=0.0, description="[m/s] measured speed above max_speed -> brake")
    obstacle_stop: bool = True
    estop_category: Literal[0, 1] = Field(
        0,
        description="IEC 60204-1 stop category of the e-stop: 0 opens the relays at once, "
        "1 brakes to a stop first",
    )
    estop_stop_speed: float = Field(
        0.05, gt=0.0, description="[m/s] category 1: relays open below this speed"
    )
    estop_brake_time: float = Field(
        3.0, gt=0.0, description="[s] category 1: relays open after this long regardless"
    )
    lidar_timeout: float = Field(
        0.3, gt=0.0, le=5.0, description="[s] no usable LiDAR scan -> the obstacle stop is blind: stop"
    )
    missed_periods: int = Field(
        10, ge=2, le=1000, description="a sensor is lost after this many of its periods without a reading"
    )
    frozen_readings: int = Field(
        3, ge=1, le=1000, description="a reading repeated bit for bit this often while moving is stuck"
    )
    degraded_speed: float = Field(0.5, gt=0.0, description="[m/s] speed limit of the degraded mode")
    degraded_hold: float = Field(
        2.0, ge=0.0, description="[s] degraded mode lasts this long after its last cause is back"
    )
    steer_check_pwm: float = Field(
        0.9, gt=0.0, le=1.0, description="steering PWM (magnitude) at which the angle must move"
    )
    steer_check_time: float = Field(
        0.3, gt=0.0, description="[s] steering PWM at steer_check_pwm this long with the angle still -> stuck"
    )
    steer_check_angle_deg: float = Field(
        0.5, gt=0.0, description="[deg] the angle has moved when it changed by more than this"
    )
    late_tick: float = Field(
        0.1, gt=0.0, description="[s] a tick this long after the one before is late (logged)"
    )

    def health(self) -> HealthConfig:
        return HealthConfig(missed_periods=self.missed_periods, frozen_readings=self.frozen_readings)


@dataclass(frozen=True)
class SafetyState:
    """Which protections are active; distances [m]; speed [m/s] last measured."""

    estop: bool = False
    watchdog: bool = False
    sensor_timeout: bool = False
    obstacle: bool = False
    speed_limited: bool = False
    overspeed: bool = False
    obstacle_distance: float = math.inf  # nearest return in the corridor, from the front bumper
    stopping_distance: float = 0.0
    speed: float = 0.0
    relays_open: bool = False  # the e-stop has cut the drive (at once in category 0, once stopped in 1)
    sensor_lost: bool = False  # a sensor a protection needs is lost: stopped until it is back
    degraded: tuple[str, ...] = ()  # why the degraded mode limits the speed (empty: not degraded)

    @property
    def latched(self) -> bool:
        return self.estop or self.watchdog or self.sensor_timeout

    @property
    def drive_allowed(self) -> bool:
        return not (self.latched or self.obstacle or self.overspeed or self.sensor_lost)

    def summary(self) -> str:
        active = [
            n
            for n in (
                "estop",
                "watchdog",
                "sensor_timeout",
                "sensor_lost",
                "obstacle",
                "overspeed",
                "speed_limited",
                "degraded",
            )
            if getattr(self, n)
        ]
        if self.estop and not self.relays_open:
            active[0] = "estop(braking)"
        return ",".join(active) if active else "ok"


@dataclass(frozen=True)
class SafeSetpoints:
    speed: float
    steer: float
    state: SafetyState


def scan_points_base(scan: LaserScan) -> np.ndarray:
    """Valid returns of a planar scan as (N,2) x, y [m] in ``base_link`` (projected on the ground plane)."""
    r = np.asarray(scan.ranges, dtype=float)
    a = scan.angles
    ok = np.isfinite(r) & (r >= scan.range_min) & (r <= scan.range_max)
    r, a = r[ok], a[ok]
    body = np.column_stack((r * np.cos(a), r * np.sin(a), np.zeros_like(r)))
    pts = body @ scan.mount.rotation.T + scan.mount.translation
    return pts[:, :2]


def _polyline_distance(points: np.ndarray, line: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance [m] of each point to the polyline and arc length [m] of its foot point."""
    a = line[:-1]
    d = np.diff(line, axis=0)
    seg = np.linalg.norm(d, axis=1)
    u = d / np.maximum(seg, 1e-12)[:, None]
    s0 = np.concatenate(([0.0], np.cumsum(seg)[:-1]))
    rel = points[:, None, :] - a[None, :, :]  # N×M×2
    t = np.clip(np.einsum("nmk,mk->nm", rel, u), 0.0, seg[None, :])
    foot = a[None] + t[..., None] * u[None]
    dist = np.linalg.norm(points[:, None, :] - foot, axis=2)
    j = np.argmin(dist, axis=1)
    n = np.arange(len(points))
    return dist[n, j], s0[j] + t[n, j]


class SafetyLayer:
    """Watchdog, e-stop, speed limit and obstacle stop around the low-level loops (see module doc)."""

    def __init__(
        self,
        cfg: RobotConfig,
        params: SafetyConfig = SafetyConfig(),
        log: FaultLog | None = None,
        requirements: tuple[Requirement, ...] = (),
        degraded: dict[str, str] | None = None,
    ):
        """``requirements``: the sensors to screen and watch (none: only the encoders' timeout, armed by a
        first reading); ``degraded``: causes of a degraded mode from the start ({cause: why})."""
        self.cfg, self.p = cfg, params
        self.log = log if log is not None else FaultLog()
        self.monitor = SensorMonitor(requirements, params.health(), self.log) if requirements else None
        self._causes: dict[str, str] = dict(degraded or {})  # explicit causes of the degraded mode
        self._degraded: tuple[str, ...] = ()
        self._degraded_until = -math.inf
        self._lost_stop: tuple[str, ...] = ()
        self._pwm = 0.0
        self._pwm_since: float | None = None
        self._pwm_angle: float | None = None
        self._angle: float | None = None
        self._last_tick: float | None = None
        g = cfg.geometry
        self.front = g.body_length - g.rear_overhang  # [m] bumper ahead of the rear axle
        self.half_width = 0.5 * (g.track + g.tire_width) + params.corridor_margin
        self.brake_current = min(
            params.brake_current or cfg.control.brake_current(cfg.drive.max_current_a),
            cfg.drive.max_current_a,
        )
        self._sp: tuple[float, float] | None = None
        self._sp_time = -math.inf
        self._estop = self._watchdog = self._sensor = False
        self._estop_since: float | None = None
        self._relays_open = False
        self._obstacle = False
        self._clear_since: float | None = None
        self._last_seen: dict[str, float] = {}
        self._estop_held = False
        self._speed = 0.0
        self._limited = False
        self._overspeed = False
        self.state = SafetyState()

    # ------------------------------------------------------------------ inputs
    def setpoint(self, speed: float, steer: float, now: float) -> None:
        """A fresh set-point: speed [m/s], steer [rad]; feeds the command watchdog."""
        self._sp = (float(speed), float(steer))
        self._sp_time = float(now)

    def estop(self, now: float, cause: str = "e-stop requested") -> None:
        if not self._estop:
            self.log.add(now, "safety", f"estop: {cause}")
            self._estop_since = float(now)
            if self.p.estop_category == 0:
                self._relays_open = True
        self._estop = True

    def screen(self, frame: SensorFrame, now: float) -> SensorFrame:
        """``frame`` without its unusable readings (see :mod:`robot.health`); the frame as it is when
        the layer watches no sensor."""
        if self.monitor is None:
            return frame
        return self.monitor.screen(frame, now, self._speed)

    def degrade(self, cause: str, now: float, why: str) -> None:
        """Enter (or stay in) the degraded mode because of ``cause`` (e.g. ``perception``), until
        :meth:`recover`."""
        if cause not in self._causes:
            self.log.add(now, cause, f"failing: {why}")
        self._causes[cause] = why

    def recover(self, cause: str, now: float) -> None:
        if self._causes.pop(cause, None) is not None:
            self.log.add(now, cause, "working again")

    def reset(self, now: float) -> bool:
        """Clear the latches (e-stop, watchdog, sensor timeout); refused while the e-stop is held."""
        if self._estop_held:
            self.log.add(now, "safety", "reset refused: e-stop still pressed")
            return False
        if self._estop or self._watchdog or self._sensor:
            self.log.add(now, "safety", "reset: latches cleared")
        self._estop = self._watchdog = self._sensor = False
        self._estop_since, self._relays_open = None, False
        self._sp = None
        self._sp_time = -math.inf
        self._last_seen.clear()
        return True

    # ------------------------------------------------------------------ per tick
    def update(self, frame: SensorFrame, now: float, path_ahead: np.ndarray | None = None) -> SafeSetpoints:
        """Filter the last set-point for this tick. path_ahead: (M,2) [m] path ahead in ``base_link``
        starting near the rear axle (None: the arc of the current steering set-point)."""
        c = self.cfg.control
        if self._last_tick is not None and now - self._last_tick >= self.p.late_tick - 1e-9:
            late = now - self._last_tick
            self.log.add(now, "host", f"late tick: {late:.3f} s after the one before")
            if self._sp is not None and not self._watchdog and late >= c.watchdog_timeout - 1e-9:
                # the host stalled longer than the command watchdog allows: no fresh set-point reached
                # the drive for that long, whatever the stack sends now
                self._watchdog = True
                self.log.add(
                    now,
                    "safety",
                    f"watchdog: no tick for {late:.3f} s (the host stalled), longer than the "
                    f"{c.watchdog_timeout:.3f} s command watchdog",
                )
        self._last_tick = now
        self._estop_held = bool(frame.estop_pressed)
        if frame.estop_pressed:
            self.estop(now, "e-stop input pressed")
        if frame.drive is not None:
            d = frame.drive
            self._speed = speed_from_rpm(d.rpm, d.gear_ratio, self.cfg.geometry.tire_radius)
        self._watch_sensors(frame, now)
        if self._estop and not self._relays_open and self._estop_since is not None:  # category 1: braking
            braked = now - self._estop_since
            if abs(self._speed) < self.p.estop_stop_speed or braked >= self.p.estop_brake_time - 1e-9:
                self._relays_open = True
                why = "stopped" if abs(self._speed) < self.p.estop_stop_speed else "brake time over"
                self.log.add(
                    now,
                    "safety",
                    f"estop: relays open after braking {braked:.2f} s ({why}, {self._speed:.2f} m/s)",
                )
        # command watchdog (armed by the first set-point)
        if self._sp is not None and not self._watchdog and now - self._sp_time >= c.watchdog_timeout - 1e-9:
            self._watchdog = True
            self.log.add(now, "safety", f"watchdog: no set-point for {now - self._sp_time:.3f} s")
        speed, steer = self._sp if self._sp is not None else (0.0, 0.0)
        degraded = self._degraded_mode(now)
        if degraded:
            speed = clamp(speed, self.p.degraded_speed)
        limited = abs(speed) > c.max_speed
        if limited and not self._limited:
            self.log.add(
                now, "safety", f"speed limit: set-point {speed:.2f} m/s clipped to {c.max_speed:.2f}"
            )
        self._limited = limited
        speed = clamp(speed, c.max_speed)
        max_steer = self.cfg.geometry.max_steer
        steer = clamp(steer, max_steer)
        over = abs(self._speed) > c.max_speed + self.p.overspeed_margin
        if over and not self._overspeed:
            self.log.add(now, "safety", f"overspeed: measured {self._speed:.2f} m/s")
        self._overspeed = over
        # obstacle stop
        d_obs, d_stop = (
            math.inf,
            self.stopping_distance(max(abs(self._speed), abs(speed) if self._obstacle else 0.0)),
        )
        if self.p.obstacle_stop and frame.lidar is not None:
            d_obs = self._nearest_in_corridor(frame.lidar, steer, speed, d_stop, path_ahead)
            blocked = d_obs <= d_stop and speed >= 0.0
            if blocked:
                if not self._obstacle:
                    self.log.add(
                        now,
                        "safety",
                        f"obstacle stop: return {d_obs:.2f} m ahead, stopping distance {d_stop:.2f} m",
                    )
                self._obstacle = True
                self._clear_since = None
            elif self._obstacle:
                self._clear_since = now if self._clear_since is None else self._clear_since
                if now - self._clear_since >= self.p.clear_time:
                    self._obstacle = False
                    self._clear_since = None
                    self.log.add(now, "safety", "obstacle cleared: resuming")
        self.state = SafetyState(
            self._estop,
            self._watchdog,
            self._sensor,
            self._obstacle,
            limited,
            over,
            d_obs,
            d_stop,
            self._speed,
            self._estop and self._relays_open,
            bool(self._lost_stop),
            degraded,
        )
        if not self.state.drive_allowed:
            speed = 0.0
        return SafeSetpoints(speed, steer, self.state)

    # ------------------------------------------------------------------ sensors
    def _watch_sensors(self, frame: SensorFrame, now: float) -> None:
        """The encoders' timeout (latched), a lost sensor a protection needs (a stop while it is lost),
        the steering's response."""
        if self.monitor is None:  # the loops' encoders, watched from their first reading
            for name, msg in (("drive", frame.drive), ("steering", frame.steering)):
                if msg is not None:
                    self._last_seen[name] = float(now)
                elif name in self._last_seen and now - self._last_seen[name] >= self.p.sensor_timeout:
                    self._latch_sensor(now, f"no {name} encoder for {now - self._last_seen[name]:.3f} s")
            return
        for r in self.monitor.lost("latch"):
            self._latch_sensor(now, f"{r.sensor} lost ({r.purpose})")
        stop = tuple(r.sensor for r in self.monitor.lost("stop"))
        if stop and not self._lost_stop:
            needs = ", ".join(f"{r.sensor} ({r.purpose})" for r in self.monitor.lost("stop"))
            self.log.add(now, "safety", f"stop: {needs} lost; braking until it is back")
        elif self._lost_stop and not stop:
            self.log.add(now, "safety", f"resuming: {', '.join(self._lost_stop)} back")
        self._lost_stop = stop
        if frame.steering is not None:
            self._angle = frame.steering.angle
        self._check_steering(now)

    def _latch_sensor(self, now: float, why: str) -> None:
        if not self._sensor:
            self._sensor = True
            self.log.add(now, "safety", f"sensor timeout: {why}; braking, latched")

    def _check_steering(self, now: float) -> None:
        """A steering loop driving its motor hard while its encoder shows no motion has lost its feedback."""
        if self._angle is None or abs(self._pwm) < self.p.steer_check_pwm:
            self._pwm_since = self._pwm_angle = None
            return
        if self._pwm_since is None or abs(self._angle - self._pwm_angle) > math.radians(
            self.p.steer_check_angle_deg
        ):
            self._pwm_since, self._pwm_angle = now, self._angle
        elif now - self._pwm_since >= self.p.steer_check_time - 1e-9:
            self._latch_sensor(
                now,
                f"steering not responding: PWM {self._pwm:+.2f} for {now - self._pwm_since:.2f} s, "
                "angle still",
            )

    def _degraded_mode(self, now: float) -> tuple[str, ...]:
        """The causes of the degraded mode now (held ``degraded_hold`` after the last one ends); logged
        when it starts, changes and ends."""
        causes = dict(self._causes)
        if self.monitor is not None:
            causes.update({r.sensor: f"{r.sensor} lost ({r.purpose})" for r in self.monitor.lost("degrade")})
        reasons = tuple(causes[k] for k in sorted(causes))
        if reasons:
            self._degraded_until = now + self.p.degraded_hold
        elif self._degraded and now < self._degraded_until:
            return self._degraded
        if reasons != self._degraded:
            if reasons:
                self.log.add(
                    now,
                    "safety",
                    f"degraded: {'; '.join(reasons)}; speed limited to {self.p.degraded_speed:.2f} m/s",
                )
            else:
                self.log.add(now, "safety", "degraded mode over: speed limit lifted")
        self._degraded = reasons
        return reasons

    def filter(self, cmd: ActuatorCommand) -> ActuatorCommand:
        """The last gate before ``Robot.send``: e-stop opens the relays (category 1: brakes until stopped);
        any other stop brakes."""
        self._pwm = float(cmd.steering_pwm) if math.isfinite(cmd.steering_pwm) else 0.0
        st = self.state
        if (st.estop or self._estop) and self._relays_open:  # an estop() between update and filter too
            return ActuatorCommand.stop(cmd.stamp, estop=True)
        if not st.drive_allowed or self._estop:  # any other stop, and a category-1 e-stop until stopped
            steer_pwm = 0.0 if st.sensor_timeout else cmd.steering_pwm
            return ActuatorCommand(cmd.stamp, DriveMode.BRAKE, self.brake_current, steer_pwm, False)
        return cmd

    # ------------------------------------------------------------------ geometry
    def stopping_distance(self, v: float) -> float:
        """[m] from the front bumper: v²/(2 a) + v t_react + margin, for speed v [m/s]."""
        return v * v / (2.0 * self.p.brake_decel) + abs(v) * self.p.reaction_time + self.p.stop_margin

    def _nearest_in_corridor(
        self, scan: LaserScan, steer: float, speed: float, d_stop: float, path_ahead: np.ndarray | None
    ) -> float:
        pts = scan_points_base(scan)
        if len(pts) == 0:
            return math.inf
        reach = self.front + max(d_stop, self.stopping_distance(abs(speed))) + 1.0
        if path_ahead is None or len(path_ahead) < 2:
            k = math.tan(steer) / self.cfg.geometry.wheelbase
            s = np.linspace(0.0, reach, 40)
            if abs(k) < 1e-6:
                line = np.column_stack((s, np.zeros_like(s)))
            else:
                line = np.column_stack((np.sin(k * s) / k, (1 - np.cos(k * s)) / k))
        else:
            line = np.asarray(path_ahead, dtype=float).reshape(-1, 2)
        near = np.linalg.norm(pts, axis=1) <= reach + self.half_width
        pts = pts[near]
        if len(pts) == 0:
            return math.inf
        dist, s = _polyline_distance(pts, line)
        ahead = (dist <= self.half_width) & (s >= self.front - 0.05)
        if np.count_nonzero(ahead) < self.p.min_points:
            return math.inf
        return float(np.sort(s[ahead] - self.front)[self.p.min_points - 1])
