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
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import Field

from robot.config import RobotConfig, Strict
from robot.hal import ActuatorCommand, DriveMode, FaultLog, LaserScan, SensorFrame
from robot.kinematics import speed_from_rpm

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

    @property
    def latched(self) -> bool:
        return self.estop or self.watchdog or self.sensor_timeout

    @property
    def drive_allowed(self) -> bool:
        return not (self.latched or self.obstacle or self.overspeed)

    def summary(self) -> str:
        active = [
            n
            for n in ("estop", "watchdog", "sensor_timeout", "obstacle", "overspeed", "speed_limited")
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

    def __init__(self, cfg: RobotConfig, params: SafetyConfig = SafetyConfig(), log: FaultLog | None = None):
        self.cfg, self.p = cfg, params
        self.log = log if log is not None else FaultLog()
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
        self._estop_held = bool(frame.estop_pressed)
        if frame.estop_pressed:
            self.estop(now, "e-stop input pressed")
        # sensor watchdog on the loops' encoders
        for name, msg in (("drive", frame.drive), ("steering", frame.steering)):
            if msg is not None:
                self._last_seen[name] = float(now)
            elif (
                name in self._last_seen
                and now - self._last_seen[name] >= self.p.sensor_timeout
                and not self._sensor
            ):
                self._sensor = True
                self.log.add(
                    now,
                    "safety",
                    f"sensor timeout: no {name} encoder for {now - self._last_seen[name]:.3f} s",
                )
        if frame.drive is not None:
            d = frame.drive
            self._speed = speed_from_rpm(d.rpm, d.gear_ratio, self.cfg.geometry.tire_radius)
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
        limited = abs(speed) > c.max_speed
        if limited and not self._limited:
            self.log.add(
                now, "safety", f"speed limit: set-point {speed:.2f} m/s clipped to {c.max_speed:.2f}"
            )
        self._limited = limited
        speed = float(np.clip(speed, -c.max_speed, c.max_speed))
        max_steer = self.cfg.geometry.max_steer
        steer = float(np.clip(steer, -max_steer, max_steer))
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
        )
        if not self.state.drive_allowed:
            speed = 0.0
        return SafeSetpoints(speed, steer, self.state)

    def filter(self, cmd: ActuatorCommand) -> ActuatorCommand:
        """The last gate before ``Robot.send``: e-stop opens the relays (category 1: brakes until stopped);
        any other stop brakes."""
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
