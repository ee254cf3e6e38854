"""Open-loop drives on flat ground: constant speed and steering set-points through the low-level speed and
steering loops on the HAL, the true trajectory as CSV and a plot (``spr drive``)."""

from __future__ import annotations

from pathlib import Path

COLUMNS = (
    "t",
    "x",
    "y",
    "yaw",
    "speed",
    "steer",
    "wheel_angle_fl",
    "wheel_angle_fr",
    "encoder_counts",
    "encoder_rpm",
    "steering_encoder",
    "drive_current_a",
    "steering_pwm",
)
"""trajectory.csv columns: t [s]; true x, y [m], yaw [rad], forward speed [m/s], virtual steering angle and
front wheel angles [rad] (ground truth); the HAL's drive encoder counts and rpm, steering encoder angle
[rad]; the efforts sent (current [A], PWM)."""


RECORD_PERIOD = 0.02
"""[s] one trajectory row every 20 ms of sim time."""


def run_drive(
    cfg, speed: float, steer: float, seconds: float, seed: int = 0, physics_dt: float = 0.002, progress=None
):
    """Drive for ``seconds`` [s] at set-points speed [m/s], steer [rad]; return the rows (tuples, COLUMNS)."""
    import numpy as np

    from robot.lowlevel import LowLevelController, run_loops_until
    from sim.backend import SimRobot
    from sim.world.robot_model import SCENE_XML_PATH

    robot = SimRobot(SCENE_XML_PATH, cfg, np.random.default_rng(seed), physics_dt=physics_dt)
    ll = LowLevelController(cfg)
    rows = []
    last = {"counts": 0, "rpm": 0.0, "steer": 0.0}

    def note(frame) -> None:
        if frame.drive is not None:
            last["counts"], last["rpm"] = frame.drive.position_counts, frame.drive.rpm
        if frame.steering is not None:
            last["steer"] = frame.steering.angle

    cmd = None
    n_rows = int(round(seconds / RECORD_PERIOD))
    try:
        for k in range(n_rows + 1):
            t_rec = k * RECORD_PERIOD
            cmd = run_loops_until(robot, ll, t_rec, speed, steer, on_frame=note) or cmd
            robot.sleep_until(t_rec)
            s = robot.ground_truth()
            rows.append(
                (
                    s.stamp,
                    s.pose.x,
                    s.pose.y,
                    s.pose.yaw,
                    s.speed,
                    s.steer,
                    s.wheel_angle_fl,
                    s.wheel_angle_fr,
                    last["counts"],
                    last["rpm"],
                    last["steer"],
                    cmd.drive_value if cmd else 0.0,
                    cmd.steering_pwm if cmd else 0.0,
                )
            )
            if progress is not None:
                progress(t_rec)
    finally:
        robot.close()
    return rows


def write_csv(path: Path, rows) -> None:
    from sim.runs.outputs import atomic_write_text

    lines = [",".join(COLUMNS)]
    for r in rows:
        lines.append(",".join(str(v) if isinstance(v, int) else f"{v:.9g}" for v in r))
    atomic_write_text(path, "\n".join(lines) + "\n")


def write_png(path: Path, rows, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    a = np.array([r[:8] for r in rows], dtype=float)
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 4.5))
    ax0.plot(a[:, 1], a[:, 2], lw=1.5)
    ax0.plot(a[0, 1], a[0, 2], "go", label="start")
    ax0.plot(a[-1, 1], a[-1, 2], "rs", label="end")
    ax0.set_aspect("equal", adjustable="datalim")
    ax0.set_xlabel("x [m]")
    ax0.set_ylabel("y [m]")
    ax0.set_title("true path of base_link")
    ax0.grid(True, alpha=0.3)
    ax0.legend()
    ax1.plot(a[:, 0], a[:, 4], color="C0")
    ax1.set_ylabel("speed [m/s]", color="C0")
    ax2 = ax1.twinx()
    ax2.plot(a[:, 0], np.degrees(a[:, 5]), color="C1")
    ax2.set_ylabel("steering angle [deg]", color="C1")
    ax1.set_xlabel("t [s]")
    ax1.grid(True, alpha=0.3)
    ax1.set_title("speed and steering (truth)")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
