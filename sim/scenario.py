"""Scenarios: one TOML file describes a run's world, robot and patrol.

``load_scenario(None)`` is the embedded default (a mixed lot of 64 spots, identical to
``scenarios/default.toml``); ``load_scenario(path, {"lot.layout": "angled", "seed": 3})`` reads a file
and applies dotted overrides; both go through :func:`robot.config.validate`, so a bad value is a one-line
:class:`robot.config.ConfigError` naming the field.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from pydantic import Field, field_validator, model_validator

from robot.config import OriginConfig, RobotConfig, Strict, load_toml, set_dotted, validate
from robot.faults import FaultConfig, check_faults
from robot.stack import StackConfig, camera_mounts
from sim.timing import check_patrol_periods
from sim.world.appearance import AppearanceConfig
from sim.world.lot import LotConfig
from sim.world.timeline import TimelineConfig

SCENARIOS_DIR = Path(__file__).resolve().parent.parent / "scenarios"


class PatrolScheduleConfig(Strict):
    """How often the robot patrols the lot (``spr patrol``). How it drives each patrol (laps, cruise
    speed, follower) is the stack's: ``[stack.patrol]``."""

    patrols: int = Field(1, ge=1, le=100, description="number of patrols (multi-patrol history)")
    interval_s: float = Field(3600.0, ge=0.0, description="[s] lot time between patrols (vehicles move)")


DEFAULT_LOT = LotConfig(
    layout="mixed",
    rows=7,
    spots_per_row=12,
    row_types=("perpendicular", "perpendicular", "angled", "angled", "cluster2x2", "cluster2x2", "parallel"),
)


class Scenario(Strict):
    """A run: where (origin), which lot, how it looks, which robot, how long and how it patrols."""

    name: str = "default"
    seed: int = Field(0, ge=0)
    origin: OriginConfig = Field(
        OriginConfig(), description="the map origin: a generated lot's paved area starts there"
    )
    lot: LotConfig = DEFAULT_LOT
    appearance: AppearanceConfig = AppearanceConfig()
    robot: RobotConfig = RobotConfig()
    duration_s: float = Field(600.0, gt=0.0, le=86400.0, description="[s] sim time limit of a run")
    patrol: PatrolScheduleConfig = PatrolScheduleConfig()
    stack: StackConfig = StackConfig()
    timeline: TimelineConfig = Field(
        TimelineConfig(), description="multi-patrol runs (spr patrol): times, vehicle changes"
    )
    layout_file: str | None = Field(
        None,
        description="GeoJSON layout (docs/layout.md) built instead of the generator's lot; its origin is "
        "the map origin",
    )
    faults: tuple[FaultConfig, ...] = Field(
        (), description="faults injected into the run ([[faults]]: what, sensor, start_s, duration_s)"
    )

    @model_validator(mode="before")
    @classmethod
    def _origin_of_layout(cls, data: Any) -> Any:
        """With a layout file, ``origin`` is the file's (the layout's local metres are relative to it)."""
        if not isinstance(data, dict) or not data.get("layout_file"):
            return data
        from sim.world.layout import layout_origin

        try:
            lat, lon = layout_origin(str(data["layout_file"]))
        except ValueError:
            return data  # reported by the layout_file check
        return {**data, "origin": {"lat": lat, "lon": lon}}

    @field_validator("layout_file")
    @classmethod
    def _layout_readable(cls, v: str | None) -> str | None:
        if v:
            from sim.world.layout import read_layout

            read_layout(v)  # every feature checked now; a ConfigError (ValueError) names the file and feature
        return v

    @model_validator(mode="after")
    def _runnable(self) -> Scenario:
        """What only the whole scenario can tell: the control tick and the sensors' periods fall on
        the patrol's physics steps; the stack's cameras are cameras of the robot; every fault can happen
        (its camera is one of the robot's, it starts before the run's end)."""
        check_patrol_periods(self.robot)
        camera_mounts(self.robot, self.stack)
        check_faults(self.faults, [c.name for c in self.robot.sensors.cameras if c.enabled], self.duration_s)
        return self

    def rngs(self) -> tuple[np.random.Generator, np.random.Generator]:
        """Independent generators for (lot, appearance), both from ``seed``."""
        lot_rng, app_rng = np.random.default_rng(self.seed).spawn(2)
        return lot_rng, app_rng


def with_occupancy_source(sc: Scenario, source: str) -> Scenario:
    """``sc`` with the vehicle footprints and occupancy of ``--occupancy-source`` (``robot.stack.
    OCCUPANCY_SOURCES``). The laser inspection mode (``lrf``) needs no camera: the robot's cameras are
    switched off (nothing is rendered, no perception runs) and markings, spots and occupancy all come
    from the vertical LRF. ConfigError on an unknown source."""
    from robot.config import ConfigError
    from robot.stack import OCCUPANCY_SOURCES

    if source not in OCCUPANCY_SOURCES:
        raise ConfigError(f"--occupancy-source: {source!r} is not one of {'|'.join(OCCUPANCY_SOURCES)}")
    vehicles, occupancy = OCCUPANCY_SOURCES[source]
    perception = sc.stack.perception.model_copy(update={"vehicle_source": vehicles})
    robot = sc.robot
    if source == "lrf":
        perception = perception.model_copy(update={"cameras": ()})
        cams = tuple(c.model_copy(update={"enabled": False}) for c in robot.sensors.cameras)
        robot = robot.model_copy(update={"sensors": robot.sensors.model_copy(update={"cameras": cams})})
    mapping = sc.stack.mapping.model_copy(update={"occupancy_source": occupancy})
    stack = sc.stack.model_copy(update={"perception": perception, "mapping": mapping})
    return sc.model_copy(update={"stack": stack, "robot": robot})


def load_scenario(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> Scenario:
    """The scenario in ``path`` (None: the embedded default) with dotted ``overrides`` applied."""
    if path is not None:
        return load_toml(Scenario, path, _layout_beside(Path(path), overrides or {}))
    data: dict[str, Any] = {}
    for k, v in (overrides or {}).items():
        data = set_dotted(data, k, v)
    return validate(Scenario, data, "<default scenario>")


def _layout_beside(path: Path, overrides: dict[str, Any]) -> dict[str, Any]:
    """A relative ``layout_file`` in a scenario file is relative to that file's folder."""
    import tomllib

    if "layout_file" in overrides:
        return overrides
    try:
        value = tomllib.loads(path.read_text()).get("layout_file")
    except (OSError, ValueError):
        return overrides  # load_toml reports it
    if isinstance(value, str) and value and not Path(value).is_absolute():
        return {**overrides, "layout_file": str(path.parent / value)}
    return overrides


def resolve_path(name: str) -> Path:
    """A scenario argument: a file path, or the name of a file in ``scenarios/`` (``tiny`` → tiny.toml)."""
    p = Path(name)
    if p.is_file() or p.suffix == ".toml":
        return p
    return SCENARIOS_DIR / f"{name}.toml"


def scenario_overrides(seed=None, layout=None, appearance=None, segmenter=None, pipelined=False) -> dict:
    """Command-line options as dotted scenario overrides (shared by the jobs that run a scenario);
    ``pipelined``: perception in a worker thread (``stack.perception.workers = 2``)."""
    o: dict = {}
    if seed is not None:
        o["seed"] = seed
    if layout is not None:
        o["lot.layout"] = layout
        if layout != "mixed":
            o["lot.row_types"] = None
    if appearance is not None:
        o["appearance.preset"] = appearance
    if segmenter is not None:
        o["stack.perception.segmenter"] = segmenter
    if pipelined:
        o["stack.perception.workers"] = 2
    return o
