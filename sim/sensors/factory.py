"""Build every enabled exteroceptive sensor of a :class:`RobotConfig` for a compiled model."""

from __future__ import annotations

import mujoco
import numpy as np

from robot.config import RobotConfig
from sim.sensors.base import SimSensor


def make_sensors(model: mujoco.MjModel, cfg: RobotConfig, rng: np.random.Generator) -> list[SimSensor]:
    """Cameras (config order), then LiDAR, then LRF; disabled ones are skipped.

    Each sensor gets its own child Generator from ``rng.spawn``; the child slots are fixed per sensor
    (one per configured camera, then LiDAR, then LRF), so enabling or disabling one sensor does not
    change another sensor's noise stream.
    """
    from sim.sensors.camera import CameraSensor
    from sim.sensors.lidar import LidarSensor
    from sim.sensors.lrf import LrfSensor

    s = cfg.sensors
    children = rng.spawn(len(s.cameras) + 2)
    out: list[SimSensor] = []
    try:
        for cam, child in zip(s.cameras, children):
            if cam.enabled:
                out.append(CameraSensor(model, cam, child))
        if s.lidar.enabled:
            out.append(LidarSensor(model, s.lidar, children[-2]))
        if s.lrf.enabled:
            out.append(LrfSensor(model, s.lrf, children[-1]))
    except Exception:
        for sensor in out:
            sensor.close()
        raise
    return out
