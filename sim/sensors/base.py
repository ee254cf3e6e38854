"""The plug-in contract between the sim backend and the simulated exteroceptive sensors."""

from __future__ import annotations

from typing import Any, Protocol

import mujoco


class SimSensor(Protocol):
    """A simulated sensor the sim backend samples every ``period`` seconds of sim time.

    ``field`` names the :class:`robot.hal.SensorFrame` field the reading goes into: ``"cameras"``
    (readings are :class:`robot.hal.CameraImage`, collected into the tuple), ``"lidar"`` or ``"lrf"``
    (:class:`robot.hal.LaserScan`).
    """

    name: str
    field: str
    period: float

    def sample(self, model: mujoco.MjModel, data: mujoco.MjData, stamp: float) -> Any:
        """Measure the world as it is in ``data`` now; ``stamp`` [s] goes into the reading."""
        ...

    def close(self) -> None:
        """Free renderers or other resources."""
        ...
