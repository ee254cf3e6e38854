"""Path following, watchdog, e-stop and obstacle stop in the full MuJoCo model (SimRobot +
LowLevelController + SafetyLayer), driven on the TRUE pose."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from robot.config import RobotConfig
from robot.follower import FollowerConfig
from robot.hal import DriveMode
from robot.lowlevel import LowLevelController
from robot.patrol import PatrolConfig, PatrolDriver
from robot.safety import SafetyConfig, SafetyLayer
from sim.backend import SimRobot
from sim.world.robot_model import flat_scene_spec

BASE = RobotConfig()
PATROL_PERIOD = 0.02  # [s] follower / patrol rate (50 Hz); the low-level loops run at their own rates


def cfg_with(lidar: bool = False) -> RobotConfig:
    s = BASE.sensors
    sensors = s.model_copy(
        update={
            "cameras": (),
            "lidar": s.lidar.model_copy(update={"enabled": lidar, "dropout_prob": 0.0}),
            "lrf": s.lrf.model_copy(update={"enabled": False}),
            "gnss": s.gnss.model_copy(update={"enabled": False}),
        }
    )
    return BASE.model_copy(update={"sensors": sensors})


class Contacts:
    """Counts contacts between robot geoms (spr/*) and vehicle/* or static/* geoms other than the ground."""

    def __init__(self, model: mujoco.MjModel):
        names = [model.geom(i).name for i in range(model.ngeom)]
        self.robot = np.array([n.startswith("spr/") for n in names])
        self.obstacle = np.array(
            [
                (n.startswith("vehicle/") or n.startswith("static/")) and not n.startswith("static/ground")
                for n in names
            ]
        )
        self.names = names
        self.hits: list[tuple[float, str, str]] = []

    def check(self, data: mujoco.MjData, t: float) -> None:
        for c in data.contact[: data.ncon]:
            a, b = int(c.geom1), int(c.geom2)
            if (self.robot[a] and self.obstacle[b]) or (self.robot[b] and self.obstacle[a]):
                self.hits.append((t, self.names[a], self.names[b]))


def run(robot, ll, safety, t_end, setpoint_fn, patrol=None, on_tick=None, stop_when=None):
    """The control loop: set-points at 50 Hz from ``setpoint_fn(now, truth)`` (None = send nothing),
    safety + low-level loops at their own rates. Returns a log of (t, x, y, v_true, drive_mode, sp_speed)."""
    now, next_sp = robot.clock(), robot.clock()
    log = []
    while now < t_end:
        frame = robot.read()
        truth = robot.ground_truth()
        if now >= next_sp - 1e-9:
            sp = setpoint_fn(now, truth)
            if sp is not None:
                safety.setpoint(sp[0], sp[1], now)
            next_sp += PATROL_PERIOD
        ahead = patrol.path_ahead(truth.pose) if (patrol is not None and frame.lidar is not None) else None
        safe = safety.update(frame, now, ahead)
        cmd = safety.filter(ll.update(frame, safe.speed, safe.steer, now))
        robot.send(cmd)
        log.append((now, truth.pose.x, truth.pose.y, truth.speed, cmd.drive_mode, safe.speed, cmd.estop))
        if on_tick is not None:
            on_tick(now, cmd)
        if stop_when is not None and stop_when(now, truth):
            break
        now = ll.next_update_time()
        robot.sleep_until(now)
    return log


@pytest.fixture(scope="module")
def lot_run():
    from sim.world.appearance import AppearanceConfig, resolve_appearance
    from sim.world.lot import LotConfig, generate_lot
    from sim.world.mjcf import world_spec

    cfg = cfg_with()
    rng = np.random.default_rng(1)
    lot = generate_lot(LotConfig(rows=1, spots_per_row=4), rng)
    app = resolve_appearance(AppearanceConfig(), lot, np.random.default_rng(1))
    model = world_spec(lot, app, cfg).compile()
    robot = SimRobot(model, cfg, np.random.default_rng(0))
    pc = PatrolConfig(laps=1, follower=FollowerConfig(v_max=1.5))
    drv = PatrolDriver(lot.route, pc, cfg.geometry.wheelbase, cfg.geometry.max_steer)
    robot.set_pose(drv.start_pose())
    ll, safety, contacts = LowLevelController(cfg), SafetyLayer(cfg), Contacts(model)
    cross, speeds = [], []

    def follow(now, truth):
        sp = drv.update(truth.pose, truth.speed)
        cross.append(drv.progress().cross_track)
        speeds.append(truth.speed)
        return sp.speed, sp.steer

    run(
        robot,
        ll,
        safety,
        120.0,
        follow,
        drv,
        on_tick=lambda t, c: contacts.check(robot.data, t),
        stop_when=lambda t, tr: drv.done and abs(tr.speed) < 0.05,
    )
    robot.close()
    return lot, drv, np.array(cross), np.array(speeds), contacts, safety


@pytest.mark.slow
def test_lot_route_at_1p5_true_pose(lot_run):
    _lot, drv, cross, speeds, contacts, safety = lot_run
    assert drv.done
    assert drv.path.length > 40.0
    rmse = float(np.sqrt(np.mean(cross**2)))
    print(
        f"lot route {drv.path.length:.1f} m: cross-track RMSE {rmse:.4f} m, max {np.abs(cross).max():.3f} m"
    )
    assert rmse <= 0.10
    assert speeds.max() == pytest.approx(1.5, abs=0.1)  # cruised at 1.5 m/s on the straights
    assert contacts.hits == []
    assert len(safety.log) == 0  # no safety event on a clean patrol


def straight_robot(cfg, obstacle_x: float | None = None):
    spec = flat_scene_spec(cfg)
    if obstacle_x is not None:  # a parked-car-sized box on the route (tall enough for the 1.08 m LiDAR)
        spec.worldbody.add_geom(
            name="vehicle/obstacle/body",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.5, 0.8, 0.8],
            pos=[obstacle_x + 0.5, 0.0, 0.8],
        )
    model = spec.compile()
    sensors = []
    if cfg.sensors.lidar.enabled:
        from sim.sensors.factory import make_sensors

        sensors = make_sensors(model, cfg, np.random.default_rng(2))
    return SimRobot(model, cfg, np.random.default_rng(0), sensors=sensors), model


def test_watchdog_brakes_within_timeout_and_robot_stops():
    cfg = cfg_with()
    robot, _ = straight_robot(cfg)
    ll, safety = LowLevelController(cfg), SafetyLayer(cfg)
    t_last = 4.0
    log = run(robot, ll, safety, 9.0, lambda now, tr: (1.5, 0.0) if now <= t_last + 1e-9 else None)
    robot.close()
    t = np.array([r[0] for r in log])
    x = np.array([r[1] for r in log])
    v = np.array([r[3] for r in log])
    brake = np.array([r[4] is DriveMode.BRAKE for r in log])
    assert v[np.searchsorted(t, t_last)] == pytest.approx(1.5, abs=0.05)
    t_trip = t[np.argmax(brake)]
    assert t_last < t_trip <= t_last + cfg.control.watchdog_timeout + 1e-9
    assert np.all(brake[t >= t_trip])  # latched
    assert all(r[5] == 0.0 for r in log if r[0] >= t_trip)  # the loops get a zero speed set-point
    stopped = np.nonzero((t > t_trip) & (np.abs(v) < 0.01))[0]
    assert stopped.size, "robot did not stop"
    i_stop, i_trip = stopped[0], np.argmax(brake)
    dist = x[i_stop] - x[i_trip]
    print(
        f"watchdog: brake {t_trip - t_last:.3f} s after the last set-point; "
        f"from {v[i_trip]:.2f} m/s stopped in "
        f"{t[i_stop] - t_trip:.2f} s over {dist:.2f} m"
    )
    assert 0.0 < dist < 1.5
    assert any("watchdog" in c for _, _, c in safety.log.entries)


def estop_run(params: SafetyConfig, t_stop: float, t_end: float):
    """Cruise at 1.5 m/s on flat ground; press the software e-stop at ``t_stop``. Returns the robot (open),
    the run's log and (time, command sent in that same tick)."""
    cfg = cfg_with()
    robot, _ = straight_robot(cfg)
    ll, safety = LowLevelController(cfg), SafetyLayer(cfg, params)
    sent = []

    def tick(now, cmd):
        if now >= t_stop and not safety.state.estop and not sent:
            safety.estop(now, "test button")
            cmd2 = safety.filter(cmd)  # the same tick: the command about to be sent
            robot.send(cmd2)
            sent.append((now, cmd2))

    log = run(robot, ll, safety, t_end, lambda now, tr: (1.5, 0.0), on_tick=tick)
    return robot, safety, log, sent[0]


def test_estop_cuts_drive_in_the_same_tick():
    robot, _, log, (now, cmd) = estop_run(SafetyConfig(), 3.0, 6.0)
    assert cmd.estop and cmd.drive_value == 0.0 and cmd.steering_pwm == 0.0
    robot.sleep_until(now + robot.physics_dt)
    assert robot.telemetry.current_a == 0.0  # relays open from the next physics step on
    after = [r for r in log if r[0] > now]
    assert all(r[6] for r in after)  # latched
    assert abs(after[-1][3]) < abs([r for r in log if r[0] <= now][-1][3])  # coasting down
    x_stop = [r for r in log if r[0] <= now][-1][1]
    print(
        f"e-stop, category 0: {after[-1][1] - x_stop:.2f} m in the first {after[-1][0] - now:.1f} s, "
        f"still at {after[-1][3]:.2f} m/s"
    )
    robot.close()


def test_estop_category_1_stops_the_robot_then_opens_the_relays():
    robot, safety, log, (now, cmd) = estop_run(SafetyConfig(estop_category=1), 3.0, 5.0)
    robot.close()
    assert cmd.drive_mode is DriveMode.BRAKE and not cmd.estop  # drive stopped in the same tick: braking
    before = [r for r in log if r[0] <= now][-1]
    assert before[3] == pytest.approx(1.5, abs=0.05)
    after = [r for r in log if r[0] > now]
    opened = next(r for r in after if r[6])  # the relays open once stopped...
    assert abs(opened[3]) < 0.1 and opened[0] - now < 1.0
    assert all(r[6] for r in after if r[0] >= opened[0])  # ...and stay open (latched)
    dist = opened[1] - before[1]
    print(
        f"e-stop, category 1: from {before[3]:.2f} m/s stopped over {dist:.2f} m in {opened[0] - now:.2f} s"
    )
    assert 0.0 < dist < 0.6
    assert any("relays open" in c for _, _, c in safety.log.entries)


@pytest.mark.slow
def test_obstacle_stops_before_contact_and_resumes_when_removed():
    cfg = cfg_with(lidar=True)
    box_x = 12.0
    robot, model = straight_robot(cfg, obstacle_x=box_x)
    route = np.array([[0.0, 0.0], [30.0, 0.0]])
    drv = PatrolDriver(
        route,
        PatrolConfig(loop=False, follower=FollowerConfig(v_max=1.5)),
        cfg.geometry.wheelbase,
        cfg.geometry.max_steer,
    )
    ll, safety, contacts = LowLevelController(cfg), SafetyLayer(cfg), Contacts(model)
    gid = model.geom("vehicle/obstacle/body").id
    t_remove = 16.0
    front = safety.front

    def tick(now, cmd):
        contacts.check(robot.data, now)
        if now >= t_remove and model.geom_pos[gid][1] == 0.0:
            model.geom_pos[gid] = (box_x + 0.5, 50.0, 0.8)  # take it away

    def follow(now, truth):
        sp = drv.update(truth.pose, truth.speed)
        return sp.speed, sp.steer

    log = run(
        robot,
        ll,
        safety,
        40.0,
        follow,
        drv,
        on_tick=tick,
        stop_when=lambda t, tr: drv.done and abs(tr.speed) < 0.05,
    )
    robot.close()
    t = np.array([r[0] for r in log])
    x = np.array([r[1] for r in log])
    v = np.array([r[3] for r in log])
    waiting = (t > t_remove - 3.0) & (t < t_remove)
    assert np.all(np.abs(v[waiting]) < 0.02), "robot did not stop for the obstacle"
    gap = box_x - (x[waiting].max() + front)
    print(f"obstacle: stopped with the bumper {gap:.2f} m before the box")
    assert 0.0 < gap < 2.0
    assert contacts.hits == []
    assert drv.done and x[-1] > 29.0  # resumed after the box was removed and finished the route
    causes = [c for _, _, c in safety.log.entries]
    assert any(c.startswith("obstacle stop") for c in causes) and any(
        c.startswith("obstacle cleared") for c in causes
    )
