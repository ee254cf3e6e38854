"""PID tuning in the twin: closed-loop tests in the full MuJoCo model, one cost per
gain set, grid or Optuna search, and the best gains written as a TOML snippet for the robot config.

Each trial builds the flat scene from the robot config with the candidate gains, and runs the *same*
:class:`robot.lowlevel.LowLevelController` the robot runs, through :class:`sim.backend.SimRobot` (motor
limits, back-EMF, tyre friction, steering load, quantised encoders). Figures are computed from what the
loop itself measures (the HAL encoders).

Tests (times [s] from the start of a trial, set-points in the loop's unit):

* ``speed``: a step 0 → 1.0 m/s (step figures), then the cruise profile 1.0 → 1.5 → 1.0 → 0.5 → 1.0 m/s
  (±0.5 m/s steps ramped at 2 m/s², or raw with ``raw_steps``; tracking RMSE over the profile), steering
  held at 0.
* ``steering``: rolling at 0.5 m/s on the VESC's own speed loop (``DriveMode.RPM``, so the result does
  not depend on the host speed gains), a step 0 → 20° (step figures), then a ±20° cosine at 0.5 Hz
  (tracking RMSE).
* The speed test holds the steering at 0 with the config's steering loop; a speed snippet therefore
  reproduces its cost exactly with the same steering gains (``gains.toml`` records them in a comment).

Each score also carries ``rmse_floor``: the RMSE of the best response the plant allows, the reference
followed at the drive's acceleration and braking limits (``robot.longitudinal``, at the gains' current
limits) or the steering's no-load rate, one loop period late (``robot.step_response.slew_limited_response``).
No gains can beat it; on raw ±0.5 m/s speed steps it is 0.060 m/s for the shipped robot (braking at
27 A; 0.058 at the tyres' limit).

The cost (dimensionless, lower is better) sums each figure over its target (BENCHMARKS.md):
rise/0.3 s + overshoot/5 % + settling/0.6 s + |ss error|/tol + RMSE/tol + 0.1·effort, where a response
that never settles or never rises is charged the whole test length; an unstable or diverging run costs
``FAIL_COST``. Every trial is seeded identically, so a gain set always gets the same cost."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from robot.config import PidConfig, RobotConfig
from robot.hal import DriveMode
from robot.kinematics import rpm_from_speed
from robot.longitudinal import longitudinal_limits
from robot.step_response import StepMetrics, effort, slew_limited_response, step_metrics, tracking_rmse

Loop = Literal["speed", "steering"]


FAIL_COST = 1.0e3


@dataclass(frozen=True)
class TestPlan:
    """Set-point schedule of one loop's test [loop unit]: a step from 0 to ``step_value`` held
    ``step_hold`` [s], then a tracking profile: ``profile`` = (value, hold [s]) segments whose changes
    are ramped at ``ramp`` [unit/s] (inf = raw steps), or, when ``sine_amplitude`` > 0, a sine of that
    amplitude and ``sine_hz`` [Hz] for ``sine_duration`` [s]."""

    loop: str
    cruise: float  # the other loop's set-point during the test (speed [m/s] for the steering test)
    step_value: float
    step_hold: float
    rmse_tol: float
    sse_tol: float
    profile: tuple[tuple[float, float], ...] = ()
    ramp: float = math.inf
    sine_amplitude: float = 0.0
    sine_hz: float = 0.5
    sine_duration: float = 0.0
    settle_band: float = 0.02

    @property
    def duration(self) -> float:
        if self.sine_amplitude > 0:
            return self.step_hold + self.sine_duration
        return self.step_hold + sum(h for _, h in self.profile)

    def reference(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        out = np.full(t.shape, self.step_value)
        tp = t - self.step_hold
        late = tp >= 0
        if self.sine_amplitude > 0:
            # starts at the step value and swings about zero: a cosine keeps the reference continuous
            out[late] = self.sine_amplitude * np.cos(2 * math.pi * self.sine_hz * tp[late])
            if abs(self.step_value - self.sine_amplitude) > 1e-12:
                raise ValueError("sine_amplitude must equal step_value (continuous reference)")
            return out
        prev, t_seg = self.step_value, 0.0
        for value, hold in self.profile:
            seg = late & (tp >= t_seg)
            ramp_t = abs(value - prev) / self.ramp if math.isfinite(self.ramp) else 0.0
            frac = np.clip((tp[seg] - t_seg) / ramp_t, 0.0, 1.0) if ramp_t > 0 else 1.0
            out[seg] = prev + (value - prev) * frac
            prev, t_seg = value, t_seg + hold
        return out


def plan_for(loop: Loop, short: bool = False, raw_steps: bool = False) -> TestPlan:
    """The standard test of a loop; ``short`` halves the holds (for quick checks).

    speed: step 0 → 1.0 m/s (3 s), then 1.0 m/s cruise with ±0.5 m/s steps (1.5, 1.0, 0.5, 1.0; 4 s each)
    ramped at 2 m/s² (inside what the drive gives, 4.1 m/s² up and 3.0 m/s² braking at 27 A, and steeper
    than any patrol profile), or raw steps with ``raw_steps`` (then the drive's limits, not the gains, set
    most of the RMSE: see ``rmse_floor``).
    steering: rolling at 0.5 m/s, step 0 → 20° (2 s), then a ±20° cosine at 0.5 Hz for 4 s.
    """
    k = 0.5 if short else 1.0
    if loop == "speed":
        return TestPlan(
            "speed",
            0.0,
            1.0,
            3.0 * k,
            rmse_tol=0.05,
            sse_tol=0.02,
            profile=((1.5, 4.0 * k), (1.0, 4.0 * k), (0.5, 4.0 * k), (1.0, 4.0 * k)),
            ramp=math.inf if raw_steps else 2.0,
        )
    if loop == "steering":
        if raw_steps:
            raise ValueError("raw_steps applies to the speed test only (the steering profile is a cosine)")
        d = math.radians
        return TestPlan(
            "steering",
            0.5,
            d(20.0),
            2.0 * k,
            rmse_tol=d(2.0),
            sse_tol=d(0.5),
            sine_amplitude=d(20.0),
            sine_hz=0.5,
            sine_duration=4.0 * k,
        )
    raise ValueError(f"unknown loop {loop!r}: expected speed or steering")


@dataclass(frozen=True)
class Trace:
    """A recorded trial: t [s], reference and measurement [loop unit], u effort [loop output unit]."""

    t: np.ndarray
    ref: np.ndarray
    y: np.ndarray
    u: np.ndarray


@dataclass(frozen=True)
class Score:
    cost: float
    step: StepMetrics | None
    rmse: float
    effort: float
    failed: bool = False
    rmse_floor: float = math.nan

    def row(self) -> dict[str, float]:
        s = self.step
        nan = math.nan
        return {
            "cost": self.cost,
            "rise_time": s.rise_time if s else nan,
            "overshoot_pct": s.overshoot if s else nan,
            "settling_time": s.settling_time if s else nan,
            "ss_error": s.steady_state_error if s else nan,
            "rmse": self.rmse,
            "rmse_floor": self.rmse_floor,
            "effort": self.effort,
        }


def with_gains(cfg: RobotConfig, loop: Loop, gains: PidConfig) -> RobotConfig:
    control = cfg.control.model_copy(update={loop: gains})
    return cfg.model_copy(update={"control": control})


def _test_config(cfg: RobotConfig) -> RobotConfig:
    """The robot with only the encoders (cameras, LiDAR, LRF, GNSS off): tuning needs nothing else."""
    s = cfg.sensors
    sensors = s.model_copy(
        update={
            "cameras": (),
            "lidar": s.lidar.model_copy(update={"enabled": False}),
            "lrf": s.lrf.model_copy(update={"enabled": False}),
            "gnss": s.gnss.model_copy(update={"enabled": False}),
            "imu": s.imu.model_copy(update={"enabled": False}),
        }
    )
    return cfg.model_copy(update={"sensors": sensors})


def run_trial(cfg: RobotConfig, plan: TestPlan, seed: int = 0) -> Trace:
    """Run one closed-loop test of ``plan`` in the flat MuJoCo scene with ``cfg``'s gains."""
    from robot.lowlevel import LowLevelController
    from sim.backend import SimRobot
    from sim.world.robot_model import PHYSICS_DT, flat_scene_spec

    cfg = _test_config(cfg)
    model = flat_scene_spec(cfg, PHYSICS_DT).compile()
    robot = SimRobot(model, cfg, np.random.default_rng(seed), physics_dt=PHYSICS_DT)
    ll = LowLevelController(cfg)
    dur = plan.duration
    cruise_rpm = rpm_from_speed(plan.cruise, cfg.drive.gear_ratio, cfg.geometry.tire_radius)
    rec_t, rec_y, rec_u = [], [], []
    t0 = robot.clock()
    try:
        now = t0
        while now - t0 <= dur:
            frame = robot.read()
            tt = now - t0
            ref = float(plan.reference(np.array([tt]))[0])
            if plan.loop == "speed":
                cmd = ll.update(frame, ref, 0.0, now)
                y, u = ll.speed, cmd.drive_value
            else:
                # the roll comes from the VESC's own speed loop (RPM mode), so the steering figures do not
                # depend on the host speed gains and a tuned steering snippet reproduces on any config
                cmd = replace(
                    ll.update(frame, 0.0, ref, now), drive_mode=DriveMode.RPM, drive_value=cruise_rpm
                )
                y, u = ll.steering, cmd.steering_pwm
            robot.send(cmd)
            if y is not None:
                if not math.isfinite(y):
                    break
                rec_t.append(tt)
                rec_y.append(y)
                rec_u.append(u)
            now = max(ll.next_update_time(), now + 1e-9)
            robot.sleep_until(now)
    finally:
        robot.close()
    t = np.array(rec_t)
    return Trace(t, plan.reference(t), np.array(rec_y), np.array(rec_u))


def score(trace: Trace, plan: TestPlan, u_max: float) -> Score:
    """One cost from the step figures, the profile RMSE and the effort (see the module doc)."""
    if len(trace.t) < 10 or not np.all(np.isfinite(trace.y)) or trace.t[-1] < plan.duration - 0.1:
        return Score(FAIL_COST, None, math.nan, math.nan, failed=True)
    step_mask = trace.t < plan.step_hold
    sm = step_metrics(
        trace.t[step_mask],
        trace.y[step_mask],
        plan.step_value,
        y0=0.0,
        y_final=None,
        final_fraction=0.1,
        settle_band=plan.settle_band,
    )
    prof = trace.t >= plan.step_hold
    rmse = tracking_rmse(trace.ref[prof], trace.y[prof])
    eff = effort(trace.u, u_max)
    if abs(sm.final_value) > 2.0 * abs(plan.step_value) or rmse > 2.0 * abs(plan.step_value):
        return Score(FAIL_COST, sm, rmse, eff, failed=True)

    def part(x: float, target: float) -> float:
        return plan.step_hold / target if not math.isfinite(x) else abs(x) / target

    cost = (
        part(sm.rise_time, 0.3)
        + part(sm.overshoot, 5.0)
        + part(sm.settling_time, 0.6)
        + part(sm.steady_state_error, plan.sse_tol)
        + part(rmse, plan.rmse_tol)
        + 0.1 * eff
    )
    return Score(float(cost), sm, rmse, eff)


def best_response(cfg: RobotConfig, plan: TestPlan, gains: PidConfig) -> Trace | None:
    """The best response the plant allows (see the module doc) on a 1 ms grid; None without rate limits."""
    if plan.loop == "speed":
        lim = longitudinal_limits(
            cfg, drive_current=max(gains.out_max, 0.0), brake_current=max(-gains.out_min, 0.0)
        )
        rise, fall = lim.accel, lim.decel
    else:
        rise = fall = math.radians(cfg.steering.max_rate_deg_s)
    if not (rise > 0.0 and fall > 0.0):
        return None
    tt = np.arange(0.0, plan.duration, 1e-3)  # fine grid: the floor of the continuous reference
    ref = plan.reference(tt)
    best = slew_limited_response(tt, ref, rise, fall, delay=1.0 / gains.rate_hz)
    return Trace(tt, ref, best, np.zeros_like(tt))


def tracking_floor(cfg: RobotConfig, plan: TestPlan, gains: PidConfig, t: np.ndarray) -> float:
    """The profile RMSE no gains can beat (see the module doc), over the span of the sample times
    ``t`` [s]."""
    best = best_response(cfg, plan, gains)
    if best is None:
        return math.nan
    t = np.asarray(t, dtype=float)
    prof = best.t >= plan.step_hold
    if len(t):
        prof &= (best.t >= t[0]) & (best.t <= t[-1])
    return tracking_rmse(best.ref[prof], best.y[prof])


def evaluate(
    cfg: RobotConfig, loop: Loop, gains: PidConfig, plan: TestPlan, seed: int = 0
) -> tuple[Score, Trace]:
    trace = run_trial(with_gains(cfg, loop, gains), plan, seed)
    u_max = max(abs(gains.out_min), abs(gains.out_max))
    sc = score(trace, plan, u_max)
    return replace(sc, rmse_floor=tracking_floor(cfg, plan, gains, trace.t)), trace
