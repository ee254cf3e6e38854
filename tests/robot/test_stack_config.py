"""The stack's settings: ``[stack]`` (a scenario's or robot.toml's) holds the libraries' own configs, every
one of them reaches the component built from it, the fields the stack sets itself are refused, and the
stack's tick helpers (rate gates, stage timing) behave."""

import dataclasses
import importlib
import inspect
import math
import pkgutil
import typing

import numpy as np
import pytest
from pydantic import BaseModel

import mapping
import perception
from perception.geometry import Pose2
from robot.config import ConfigError, RobotConfig, dump_toml, read_toml, validate
from robot.runner import RobotRunConfig
from robot.stack import RateGate, Stack, StackConfig, StackTiming

ROUTE = np.array([[0.0, 0.0], [20.0, 0.0]])

# dotted path under [stack] -> non-default value, and how to read it back from a built Stack
REACHED = {
    "perception.classical.white_ratio": (1.5, lambda s: s.pipelines["left"].segmenter.config.white_ratio),
    "perception.pipeline.hough.rho": (0.03, lambda s: s.pipelines["left"].config.hough.rho),
    "perception.pipeline.clustering.max_gap": (0.4, lambda s: s.pipelines["right"].config.clustering.max_gap),
    "perception.pipeline.mask_filter.min_area": (
        0.05,
        lambda s: s.pipelines["left"].config.mask_filter.min_area,
    ),
    "perception.pipeline.ground_abs": (0.07, lambda s: s.pipelines["left"].config.ground_abs),
    "perception.bev_resolution": (0.04, lambda s: s.pipelines["left"].config.bev.m_per_px),
    "perception.vehicles.max_range": (7.0, lambda s: s.pipelines["left"].vehicle_detector.config.max_range),
    "perception.rgbd_every": (3, lambda s: s.pipelines["left"].vehicle_detector.every),
    "localisation.ekf.gyro_std": (0.01, lambda s: s.ekf.config.gyro_std),
    "localisation.lidar_slam.voxel": (0.2, lambda s: s.slam.config.voxel),
    "mapping.line_map.gap_gate": (0.7, lambda s: s.line_map.config.gap_gate),
    "mapping.occupancy.eps": (0.9, lambda s: s.tracks.config.eps),
    "mapping.inspection.paint.paint_sigma": (5.0, lambda s: s.inspector.cfg.paint.paint_sigma),
    "mapping.spots.join_gap": (1.1, lambda s: s.cfg.mapping.spots.join_gap),
    "mapping.hidden_gaps.max_gap": (5.0, lambda s: s.cfg.mapping.hidden_gaps.max_gap),
    "mapping.under_vehicles.shrink": (0.2, lambda s: s.cfg.mapping.under_vehicles.shrink),
    "mapping.junctions.reach": (0.3, lambda s: s.cfg.mapping.junctions.reach),
    "mapping.structure.min_length": (9.0, lambda s: s.cfg.mapping.structure.min_length),
    "mapping.inspection.vehicle_min_height": (0.4, lambda s: s.inspector.cfg.vehicle_min_height),
    "patrol.laps": (3, lambda s: s.patrol.cfg.laps),
    "patrol.follower.v_max": (1.3, lambda s: s.patrol.cfg.follower.v_max),
    "safety.stop_margin": (0.7, lambda s: s.safety.p.stop_margin),
}


def _nested(dotted: str, value) -> dict:
    out: dict = {}
    node = out
    *parents, last = dotted.split(".")
    for p in parents:
        node = node.setdefault(p, {})
    node[last] = value
    return out


def _merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _stack(cfg: StackConfig, robot: RobotConfig = RobotConfig()) -> Stack:
    return Stack(robot, cfg, ROUTE, (43.4723, -80.5449), Pose2())


def test_the_default_robot_and_the_default_stack_fit_together():
    stack = _stack(StackConfig())
    assert set(stack.pipelines) == {"left", "right"}
    assert [c.name for c in RobotConfig().sensors.cameras] == ["left", "right"]


@pytest.mark.parametrize(
    "mount, message",
    [
        ({"z": 1.0, "pitch_deg": 28.0}, ""),  # the shipped side camera
        ({"z": 1.0, "pitch_deg": 0.0}, ""),  # level: the ground below the horizon is in view
        ({"z": 1.0, "pitch_deg": 90.0}, ""),  # straight down: the box's near part is in view
        ({"z": 1.0, "pitch_deg": -60.0}, "sees none of the ground"),  # at the sky
        ({"z": 400.0, "pitch_deg": 28.0}, "sees none of the ground"),  # so high its view is far away
        ({"z": 0.0, "pitch_deg": 28.0}, "not above the ground"),
    ],
)
def test_a_perception_camera_must_see_the_ground_it_maps(mount, message):
    cam = {"name": "left", "mount": {"x": 0.5, "y": 0.26, "yaw_deg": 90.0, **mount}}
    data = {"robot": {"sensors": {"cameras": [cam]}}, "stack": {"perception": {"cameras": ["left"]}}}
    if not message:
        validate(RobotRunConfig, data)
        return
    with pytest.raises(ConfigError, match=message) as err:
        validate(RobotRunConfig, data)
    assert "robot.sensors.cameras.0.mount" in str(err.value)


@pytest.mark.parametrize("dotted", sorted(REACHED))
def test_every_library_setting_reaches_its_component_from_a_scenario_and_from_robot_toml(dotted, tmp_path):
    from sim.scenario import Scenario

    value, read = REACHED[dotted]
    base = {"perception": {"segmenter": "classical"}}
    data = _merge(base, _nested(dotted, value))
    assert read(_stack(validate(StackConfig, base))) != value  # the default differs
    sc = validate(Scenario, {"stack": data}, "sc.toml")
    assert read(_stack(sc.stack, sc.robot)) == value
    toml = tmp_path / "robot.toml"
    toml.write_text(dump_toml(validate(RobotRunConfig, {"stack": data})))
    run = validate(RobotRunConfig, read_toml(toml), str(toml))
    assert read(_stack(run.stack, run.robot)) == value


def _configs_in(annotation, seen: set) -> None:
    for t in (annotation, *typing.get_args(annotation)):
        if (
            isinstance(t, type)
            and (dataclasses.is_dataclass(t) or issubclass(t, BaseModel))
            and t not in seen
        ):
            seen.add(t)
            hints = (
                t.model_fields.items()
                if issubclass(t, BaseModel)
                else ((f.name, f) for f in dataclasses.fields(t))
            )
            for name, _f in hints:
                _configs_in(typing.get_type_hints(t, include_extras=True)[name], seen)
        elif t is not annotation:
            _configs_in(t, seen)


# library configs the stack does not use: the multi-patrol comparison, the paper's guideline extractor
# run on its own, the anonymiser
NOT_IN_THE_STACK = {
    "AlignConfig",
    "CompareConfig",
    "GuidelineConfig",
    "PlateConfig",
    # the multi-patrol inspection: assembled from [stack.mapping] and the timeline's
    # (or spr robot patrol's) settings, not a section of its own
    "HistoryConfig",
}


def test_every_config_of_perception_and_mapping_is_in_the_stack_config():
    seen: set = set()
    _configs_in(StackConfig, seen)
    reachable = {t.__name__ for t in seen}
    library = set()
    for pkg in (perception, mapping):
        for info in pkgutil.iter_modules(pkg.__path__):
            mod = importlib.import_module(f"{pkg.__name__}.{info.name}")
            for name, obj in inspect.getmembers(mod, inspect.isclass):
                if obj.__module__ == mod.__name__ and name.endswith("Config"):
                    library.add(name)
    assert library - NOT_IN_THE_STACK <= reachable, sorted(library - NOT_IN_THE_STACK - reachable)
    assert not (NOT_IN_THE_STACK & reachable)


@pytest.mark.parametrize(
    "data,message",
    [
        (
            {"perception": {"pipeline": {"bev": {"x_min": 0.0}}}},
            "stack.perception.pipeline: .*bev .*bev_near",
        ),
        (
            {"perception": {"pipeline": {"mask_filter": {"max_range": 6.0}}}},
            "mask_filter.max_range .*stack.perception.bev_far",
        ),
        (
            {"perception": {"pipeline": {"clustering": {"pixel_size": 0.05}}}},
            "clustering.pixel_size .*bev_resolution",
        ),
        ({"localisation": {"ekf": {"wheelbase": 1.0}}}, "stack.localisation.ekf: .*robot.geometry.wheelbase"),
        ({"localisation": {"ekf": {"gnss_lever_arm": [0.1, 0.0]}}}, "robot.sensors.gnss.mount"),
        ({"mapping": {"spots": {"join_gapp": 1.0}}}, "stack.mapping.spots.join_gapp: unknown key"),
        ({"mapping": {"line_map": {"angle_gate_deg": 60.0}}}, "stack.mapping.line_map: .*angle_gate_deg"),
        ({"mapping": {"occupancy": {"eps": "wide"}}}, "stack.mapping.occupancy.eps: .*'wide'"),
        ({"mapping": {"vehicle_eps": 0.5}}, "stack.mapping.vehicle_eps: unknown key"),
        ({"perception": {"workers": 3}}, "stack.perception.workers"),
    ],
)
def test_bad_and_set_elsewhere_fields_are_one_line_errors(data, message):
    with pytest.raises(ConfigError, match=message) as err:
        validate(RobotRunConfig, {"stack": data}, "robot.toml")
    assert "\n" not in str(err.value) and str(err.value).startswith("robot.toml: stack.")


def test_fields_set_by_the_stack_are_left_out_of_dumps_and_set_from_the_robot():
    dumped = StackConfig().model_dump(mode="json")
    assert "bev" not in dumped["perception"]["pipeline"]
    assert set(dumped["perception"]["pipeline"]["mask_filter"]) == {
        "max_thickness",
        "min_area",
        "min_elongation",
    }
    assert "pixel_size" not in dumped["perception"]["pipeline"]["clustering"]
    assert not {"wheelbase", "gnss_lever_arm"} & set(dumped["localisation"]["ekf"])
    robot = validate(
        RobotConfig, {"geometry": {"wheelbase": 0.9}, "sensors": {"gnss": {"mount": {"x": 0.3}}}}
    )
    stack = _stack(validate(StackConfig, {"perception": {"segmenter": "classical"}}), robot)
    assert stack.ekf.config.wheelbase == 0.9 and stack.ekf.config.gnss_lever_arm == (0.3, 0.0)
    left = stack.pipelines["left"].config
    assert left.mask_filter.max_range == 8.0 and left.bev.x_min < left.bev.x_max


def test_a_resolved_stack_config_round_trips():
    from sim.scenario import Scenario

    data = {"stack": {}}
    for dotted, (value, _read) in REACHED.items():
        data["stack"] = _merge(data["stack"], _nested(dotted, value))
    sc = validate(Scenario, data)
    again = validate(Scenario, __import__("tomllib").loads(dump_toml(sc)))
    assert again == sc and again.stack.mapping.inspection.paint.paint_sigma == 5.0


def test_the_depth_check_switch_and_its_threshold():
    from perception.pipeline import PipelineConfig

    off = _stack(validate(StackConfig, {"perception": {"segmenter": "classical", "ground_check": False}}))
    assert off.pipelines["left"].config.ground_rel is None
    with pytest.raises(ConfigError, match="ground_rel is None but ground_check is on"):
        validate(StackConfig, {"perception": {"pipeline": PipelineConfig(ground_rel=None)}})


# --------------------------------------------------------------------------------------------- the tick
def test_rate_gate_runs_once_per_period_despite_float_steps():
    gate = RateGate(0.1)
    runs = [k for k in range(101) if gate.due(k * 0.004 * (1 - 1e-12))]  # ticks a little short
    assert runs == [0, 25, 50, 75, 100]
    assert not gate.due(0.4 + 0.05) and gate.due(0.5)
    first = RateGate(math.inf)
    assert first.due(0.0) and not first.due(1e9)


def test_stage_timing_sums_per_name_and_times_a_failing_block():
    t = StackTiming()
    for _ in range(3):
        with t.stage("a"):
            pass
    with pytest.raises(RuntimeError), t.stage("b"):
        raise RuntimeError("x")
    assert set(t.seconds) == {"a", "b"} and all(v >= 0.0 for v in t.seconds.values())


def test_the_tick_has_no_import_and_one_call_per_stage():
    src = inspect.getsource(Stack.step)
    assert "import" not in src
    # SLAM and the LRF grid are called through the guard that turns their failure into a fault
    calls = ("_estimate(", "self._register", "self.inspector.add", "_perceive(", "update_spots(", "_control(")
    for call in calls:
        assert src.count(call) == 1, call
