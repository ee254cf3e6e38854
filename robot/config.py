"""Robot configuration and the one TOML loader every config file goes through.

Defaults live here, once. A file is validated at the boundary (:func:`validate`): an unknown key, a wrong
type or an out-of-range value raises :class:`ConfigError` whose message names the file, the field's dotted
path and the value. Types are strict there, as the file's values have types of their own
(:func:`type_problem`): a string is not a number (``seed = "3"``), a boolean not a number
(``duration_s = true``), a float not an integer (``rows = 2.0``); only an integer is taken for a float.
Every float of a config model is finite (no ``nan``, ``inf``) unless its field says otherwise
(``Field(allow_inf_nan=True)``).
Angles in user-facing config carry ``_deg``; everything else is SI.
"""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
import types
import typing
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    ValidationError,
    WrapSerializer,
    model_validator,
)

from perception.geometry import CameraIntrinsics, Mount


class ConfigError(ValueError):
    """A configuration file or value is invalid. ``str(err)`` is one line naming file and field."""


class Strict(BaseModel):
    """Base for all config models: unknown keys are errors, models are immutable, floats are finite (the
    library dataclasses a model holds too); :func:`validate` adds strict types."""

    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True, allow_inf_nan=False)


# --------------------------------------------------------------------------------------------- mounts
class MountConfig(Strict):
    """Sensor pose in ``base_link``: x, y, z [m], roll/pitch/yaw [deg] (positive pitch looks down)."""

    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    roll_deg: float = 0.0
    pitch_deg: float = 0.0
    yaw_deg: float = 0.0

    def to_mount(self) -> Mount:
        return Mount(
            self.x,
            self.y,
            self.z,
            math.radians(self.roll_deg),
            math.radians(self.pitch_deg),
            math.radians(self.yaw_deg),
        )


# --------------------------------------------------------------------------------------------- chassis
class GeometryConfig(Strict):
    """Table 3.1 of the thesis."""

    wheelbase: float = Field(0.85, gt=0.1, le=5.0, description="[m] rear to front axle")
    track: float = Field(0.585, gt=0.1, le=3.0, description="[m] wheel centre to wheel centre")
    tire_radius: float = Field(0.23, gt=0.02, le=1.0, description="[m]")
    tire_width: float = Field(0.09, gt=0.01, le=0.5, description="[m]")
    height: float = Field(1.02, gt=0.1, le=3.0, description="[m] overall height")
    body_length: float = Field(1.25, gt=0.1, le=6.0, description="[m] chassis box length")
    body_width: float = Field(0.50, gt=0.1, le=3.0, description="[m] chassis box width (between the wheels)")
    rear_overhang: float = Field(0.20, ge=0.0, le=2.0, description="[m] body behind the rear axle")
    max_steer_deg: float = Field(35.0, gt=1.0, lt=60.0, description="[deg] virtual (bicycle) steering limit")
    mass: float = Field(90.0, gt=1.0, le=2000.0, description="[kg] total mass")
    com_height: float = Field(0.35, gt=0.0, le=2.0, description="[m] centre of mass above ground")

    @property
    def max_steer(self) -> float:
        return math.radians(self.max_steer_deg)

    @model_validator(mode="after")
    def _check(self) -> GeometryConfig:
        if self.body_width >= self.track:
            raise ValueError(f"body_width {self.body_width} must be narrower than track {self.track}")
        return self


class DriveConfig(Strict):
    """BLDC rear drive through a differential, commanded by the VESC."""

    gear_ratio: float = Field(22.0, gt=1.0, le=200.0, description="motor revs per wheel rev")
    max_current_a: float = Field(40.0, gt=0.0, le=500.0, description="[A] motor phase current limit")
    torque_constant: float = Field(0.11, gt=0.0, le=5.0, description="[N m/A] motor Kt")
    max_motor_rpm: float = Field(
        5800.0, gt=100.0, le=50000.0, description="[rpm] no-load speed at battery voltage"
    )
    motor_inertia: float = Field(4.0e-4, gt=0.0, le=1.0, description="[kg m²] rotor inertia")
    battery_voltage: float = Field(46.8, gt=0.0, le=100.0, description="[V] 13S Li-ion nominal")
    encoder_counts_per_rev: int = Field(16384, ge=4, description="AS5047P 14-bit")
    rolling_resistance: float = Field(0.015, ge=0.0, le=0.5, description="rolling resistance coefficient")
    wheel_friction: float = Field(1.0, gt=0.05, le=3.0, description="tyre–asphalt sliding friction")
    phase_resistance: float = Field(
        0.05, gt=0.0, le=10.0, description="[Ω] motor phase resistance (voltage limit)"
    )


class SteeringConfig(Strict):
    """12 V DC motor through a rack and pinion, Roboclaw PWM, absolute encoder on the Teensy."""

    motor_stall_torque: float = Field(
        6.0, gt=0.0, le=100.0, description="[N m] at the steering axis, full PWM"
    )
    max_rate_deg_s: float = Field(
        120.0, gt=1.0, le=2000.0, description="[deg/s] no-load steering rate, full PWM"
    )
    encoder_bits: int = Field(12, ge=6, le=20, description="absolute encoder resolution over one turn")
    encoder_noise_counts: float = Field(
        0.5,
        ge=0.0,
        le=100.0,
        description="[counts] RMS output noise of the encoder with its shaft still (a 12-bit magnetic "
        "encoder without output filter: about half a count); 0 for one whose reading never dithers",
    )
    damping: float = Field(0.5, ge=0.0, le=100.0, description="[N m s/rad] linkage viscous damping")


class PidConfig(Strict):
    """A PID loop's gains and limits. rate_hz is the loop rate; output in the loop's effort unit."""

    kp: float = Field(ge=0.0)
    ki: float = Field(0.0, ge=0.0)
    kd: float = Field(0.0, ge=0.0)
    rate_hz: float = Field(gt=0.0, le=10000.0)
    out_min: float
    out_max: float
    d_filter_hz: float = Field(20.0, gt=0.0, description="[Hz] first-order low-pass on the derivative")
    rate_limit: float = Field(
        math.inf, gt=0.0, allow_inf_nan=True, description="max output change per second (inf: none)"
    )
    feedforward: float = Field(0.0, description="output per unit set-point, added to the PID output")

    @model_validator(mode="after")
    def _check(self) -> PidConfig:
        if self.out_min >= self.out_max:
            raise ValueError(f"out_min {self.out_min} must be below out_max {self.out_max}")
        return self


class ControlConfig(Strict):
    """Host-side loops on top of the HAL."""

    # Defaults tuned in the twin (flat ground, 90 kg): 0 -> 1.5 m/s and 0 -> 20 deg steps settle (2 %) in
    # about 0.45 s and 0.35 s with < 2 % overshoot (tests/robot/test_lowlevel.py). The speed loop brakes
    # with at most 27 A: more locks the rear wheels on dry asphalt (about 32 A, 30 A in the twin; see
    # robot.longitudinal), and a locked wheel neither stops the robot sooner nor measures its speed.
    speed: PidConfig = PidConfig(kp=120.0, ki=120.0, kd=0.0, rate_hz=100.0, out_min=-27.0, out_max=40.0)
    steering: PidConfig = PidConfig(kp=10.0, ki=4.0, kd=0.3, rate_hz=250.0, out_min=-1.0, out_max=1.0)
    dt: float = Field(
        0.004,
        gt=0.0,
        le=0.1,
        description="[s] host control tick: the stack runs once a tick, the 250 Hz steering loop too",
    )
    max_speed: float = Field(2.0, gt=0.0, le=10.0, description="[m/s] safety speed limit")
    watchdog_timeout: float = Field(
        0.5, gt=0.0, le=10.0, description="[s] no fresh command -> brake, latched"
    )

    def brake_current(self, max_current: float) -> float:
        """[A] how hard a stop brakes: the speed loop's braking limit (-speed.out_min), within the drive's
        ``max_current``; the whole current when the loop never brakes (out_min >= 0)."""
        return min(-self.speed.out_min, max_current) if self.speed.out_min < 0.0 else max_current


# --------------------------------------------------------------------------------------------- sensors
class CameraConfig(Strict):
    name: str = "front"
    enabled: bool = True
    width: int = Field(640, ge=16, le=4096)
    height: int = Field(480, ge=16, le=4096)
    hfov_deg: float = Field(90.0, gt=10.0, lt=170.0)
    rate_hz: float = Field(10.0, gt=0.0, le=120.0)
    mount: MountConfig = MountConfig(x=0.95, y=0.0, z=1.0, pitch_deg=30.0)
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    depth: bool = False
    noise_std: float = Field(2.0, ge=0.0, le=50.0, description="sensor noise, 8-bit levels (1σ)")
    exposure: float = Field(1.0, gt=0.0, le=10.0, description="gain applied before quantisation")

    @model_validator(mode="after")
    def _a_lens(self) -> CameraConfig:
        from perception.camera import distortion_problem

        problem = distortion_problem(self.intrinsics())
        if problem:
            raise ValueError(
                f"distortion: {list(self.distortion)} is no lens over the {self.width}x{self.height} image:"
                f" {problem}"
            )
        return self

    def intrinsics(self) -> CameraIntrinsics:
        return CameraIntrinsics.from_fov(self.width, self.height, self.hfov_deg, self.distortion)


# The robot's cameras: one each side, looking across the stalls the route passes (a forward camera, the
# ``CameraConfig()`` default, sees the stalls beside an aisle only at long range).
PATROL_CAMERAS = (
    CameraConfig(
        name="left",
        rate_hz=5.0,
        depth=True,
        mount=MountConfig(x=0.5, y=0.26, z=1.0, pitch_deg=28.0, yaw_deg=90.0),
    ),
    CameraConfig(
        name="right",
        rate_hz=5.0,
        depth=True,
        mount=MountConfig(x=0.5, y=-0.26, z=1.0, pitch_deg=28.0, yaw_deg=-90.0),
    ),
)


class LidarConfig(Strict):
    """Horizontal 2D LiDAR for SLAM."""

    enabled: bool = True
    rate_hz: float = Field(10.0, gt=0.0, le=100.0)
    fov_deg: float = Field(360.0, gt=1.0, le=360.0)
    resolution_deg: float = Field(0.5, gt=0.01, le=10.0)
    range_min: float = Field(0.1, ge=0.0)
    range_max: float = Field(30.0, gt=0.5, le=300.0)
    range_noise_std: float = Field(0.01, ge=0.0, le=1.0, description="[m] 1σ")
    dropout_prob: float = Field(0.01, ge=0.0, le=1.0)
    mount: MountConfig = MountConfig(x=0.6, y=0.0, z=1.08)


class LrfConfig(Strict):
    """Vertical-plane laser range finder (Hokuyo UTM-30LX-like) with reflection intensity."""

    enabled: bool = True
    rate_hz: float = Field(40.0, gt=0.0, le=100.0)
    fov_deg: float = Field(270.0, gt=1.0, le=360.0)
    resolution_deg: float = Field(0.25, gt=0.01, le=10.0)
    range_min: float = Field(0.1, ge=0.0)
    range_max: float = Field(30.0, gt=0.5, le=300.0)
    range_noise_std: float = Field(0.01, ge=0.0, le=1.0, description="[m] 1σ (UTM-30LX: ±0.03 m)")
    intensity_noise_std: float = Field(0.02, ge=0.0, le=1.0)
    dropout_prob: float = Field(0.0, ge=0.0, le=1.0)
    # Scan plane perpendicular to the ground and to the driving direction, the 270° fan centred straight
    # down (body x -> down, body y -> left): both sides of the aisle are seen up to 45° above horizontal.
    mount: MountConfig = MountConfig(x=0.3, y=0.0, z=1.30, pitch_deg=90.0)


class ImuConfig(Strict):
    enabled: bool = True
    rate_hz: float = Field(100.0, gt=0.0, le=2000.0)
    gyro_noise_std: float = Field(0.002, ge=0.0, description="[rad/s] 1σ white noise")
    gyro_bias_std: float = Field(0.001, ge=0.0, description="[rad/s] 1σ of the bias drawn at start")
    gyro_bias_walk: float = Field(0.0, ge=0.0, description="[rad/s/sqrt(s)] random walk of that bias")
    accel_noise_std: float = Field(0.05, ge=0.0, description="[m/s²] 1σ")
    accel_bias_std: float = Field(0.02, ge=0.0, description="[m/s²] 1σ")
    mount: MountConfig = MountConfig(x=0.4, y=0.0, z=0.4)


class GnssOutage(Strict):
    start: float = Field(ge=0.0, description="[s] sim time")
    duration: float = Field(gt=0.0, description="[s]")


class GnssConfig(Strict):
    enabled: bool = True
    rate_hz: float = Field(5.0, gt=0.0, le=100.0)
    noise_std: float = Field(0.5, ge=0.0, description="[m] 1σ horizontal white noise")
    bias_std: float = Field(0.3, ge=0.0, description="[m] 1σ of a slowly wandering bias")
    bias_tau: float = Field(60.0, gt=0.0, description="[s] bias correlation time")
    multipath_prob: float = Field(0.0, ge=0.0, le=1.0, description="per-fix probability of a multipath jump")
    multipath_jump: float = Field(10.0, ge=0.0, description="[m] size of a multipath jump")
    outages: tuple[GnssOutage, ...] = ()
    outage_rate_per_h: float = Field(0.0, ge=0.0, description="random outages (besides outages) per hour")
    outage_mean_s: float = Field(10.0, gt=0.0, description="[s] mean duration of a random outage")
    mount: MountConfig = MountConfig(x=0.4, y=0.0, z=1.05)


class EncoderConfig(Strict):
    rate_hz: float = Field(100.0, gt=0.0, le=10000.0, description="drive encoder (VESC telemetry) rate")
    steering_rate_hz: float = Field(250.0, gt=0.0, le=10000.0, description="steering encoder rate")
    speed_scale: float = Field(
        1.0, gt=0.5, lt=2.0, description="drive odometry per true wheel travel (tyre radius, slip on average)"
    )
    slip_std: float = Field(0.0, ge=0.0, le=0.5, description="1σ of the odometry's wandering scale error")
    slip_tau: float = Field(10.0, gt=0.0, description="[s] correlation time of that wander")


class SensorsConfig(Strict):
    cameras: tuple[CameraConfig, ...] = Field(
        PATROL_CAMERAS, description="the side pair (left/right) unless the file lists the cameras"
    )
    lidar: LidarConfig = LidarConfig()
    lrf: LrfConfig = LrfConfig()
    imu: ImuConfig = ImuConfig()
    gnss: GnssConfig = GnssConfig()
    encoders: EncoderConfig = EncoderConfig()

    @model_validator(mode="after")
    def _unique_names(self) -> SensorsConfig:
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise ValueError(f"camera names must be unique, got {names}")
        return self


class OriginConfig(Strict):
    """WGS84 position of the ``map`` frame's origin [deg] (x east, y north of it); a generated lot's
    paved area starts there (its south-west corner)."""

    lat: float = Field(43.4723, ge=-90.0, le=90.0)
    lon: float = Field(-80.5449, ge=-180.0, le=180.0)


class RobotConfig(Strict):
    """Everything about the SPR itself: the same file configures the sim model and the real robot."""

    name: str = "spr"
    geometry: GeometryConfig = GeometryConfig()
    drive: DriveConfig = DriveConfig()
    steering: SteeringConfig = SteeringConfig()
    control: ControlConfig = ControlConfig()
    sensors: SensorsConfig = SensorsConfig()


# --------------------------------------------------------------------------------------------- loader
M = TypeVar("M", bound=BaseModel)


def _format_error(source: str, err: ValidationError) -> str:
    e = err.errors()[0]
    loc = ".".join(str(p) for p in e["loc"]) or "<root>"
    msg = e["msg"]
    unknown = e["type"] in ("extra_forbidden", "unexpected_keyword_argument")  # models, dataclasses
    if unknown:
        msg = "unknown key"
    value = e.get("input")
    shown = "" if unknown or e["type"] == "missing" or isinstance(value, dict) else f" (got {_short(value)})"
    more = f" [+{len(err.errors()) - 1} more]" if len(err.errors()) > 1 else ""
    if e["type"] == "value_error":  # a model's own check: its message may name a field inside the model
        msg = msg.removeprefix("Value error, ")
        if not e["loc"]:  # a check of the whole file: its message names fields
            return f"{source}: {msg}{more}".replace("\n", " ")
        if _FIELD_FIRST.match(msg):  # "distortion: ..." of the model at loc
            return f"{source}: {loc}.{msg}{more}".replace("\n", " ")
    return f"{source}: {loc}: {msg}{shown}{more}".replace("\n", " ")


_FIELD_FIRST = re.compile(r"[A-Za-z_][\w.]*: ")


def _short(value: Any, limit: int = 80) -> str:
    """``repr(value)`` cut to ``limit`` characters (a long list is named, not printed)."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _kind(tp: Any) -> str:
    """What a TOML value of type ``tp`` is called in messages (pydantic's words)."""
    tp = _unannotated(tp)
    origin = typing.get_origin(tp)
    if tp is type(None):
        return "null"
    if origin in (typing.Union, types.UnionType):
        return " or ".join(dict.fromkeys(_kind(a) for a in typing.get_args(tp)))
    if origin in (tuple, list, set, frozenset) or tp in (tuple, list):
        return "array"
    if origin is dict or tp is dict or _fields_of(tp) is not None:
        return "table"
    return {bool: "boolean", int: "integer", float: "number", str: "string", Path: "string"}.get(tp, "value")


def _unannotated(tp: Any) -> Any:
    while typing.get_origin(tp) is Annotated:
        tp = typing.get_args(tp)[0]
    return tp


def _fields_of(tp: Any) -> dict[str, Any] | None:
    """Field name → annotation of a pydantic model or a dataclass type; None for any other type."""
    if isinstance(tp, type) and issubclass(tp, BaseModel):
        return {name: f.annotation for name, f in tp.model_fields.items()}
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        hints = typing.get_type_hints(tp, include_extras=True)
        return {f.name: hints.get(f.name, Any) for f in dataclasses.fields(tp)}
    return None


def _nonfinite_in(value: Any) -> bool:
    if isinstance(value, float):
        return not math.isfinite(value)
    return isinstance(value, (tuple, list)) and any(_nonfinite_in(v) for v in value)


def _takes_nonfinite(tp: type, name: str) -> bool:
    """Whether field ``name`` of the model or dataclass ``tp`` takes ``nan``/``inf``: when the field says
    so (``Field(allow_inf_nan=True)``) or its default is not finite (``inf``: none, no limit)."""
    if issubclass(tp, BaseModel):
        info = tp.model_fields[name]
        for m in info.metadata:
            if getattr(m, "allow_inf_nan", None) is not None:
                return bool(m.allow_inf_nan)
        return _nonfinite_in(info.default)
    field = next(f for f in dataclasses.fields(tp) if f.name == name)
    return _nonfinite_in(field.default)


def type_problem(tp: Any, value: Any, path: str = "", finite: bool = True) -> tuple[str, str, Any] | None:
    """The first place where plain data ``value`` (a TOML file's tables) does not have the type that the
    annotation ``tp`` asks for, as (dotted path, message, the value); None when every value has its type.

    Strict, as a file's values are typed: a string is never a number, a boolean never a number, a float
    never an integer; an integer is a float, a list a tuple. Tables are followed into pydantic models
    and dataclasses, field by field (unknown keys, ranges and the rest are left to the model). A float is
    finite unless its field takes ``nan``/``inf`` (:func:`_takes_nonfinite`), in the library configs a
    model holds too."""
    tp = _unannotated(tp)
    if tp is Any:
        return None
    if tp is type(None):
        return None if value is None else (path, "Input should be null", value)
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if any(type_problem(a, value, path, finite) is None for a in args):
            return None
        given = [a for a in args if a is not type(None)]
        if value is not None and len(given) == 1:  # an optional value: what is wrong inside it
            return type_problem(given[0], value, path, finite)
        return path, f"Input should be a valid {_kind(tp)}", value
    if origin is Literal:
        if any(type(a) is type(value) and a == value for a in args):
            return None
        return path, "Input should be " + " or ".join(repr(a) for a in args), value
    fields = _fields_of(tp)
    if fields is not None:
        if isinstance(value, tp):
            return None
        if not isinstance(value, dict):
            return path, "Input should be a valid table", value
        for k, v in value.items():
            if k in fields:
                fin = not _takes_nonfinite(tp, k)
                bad = type_problem(fields[k], v, f"{path}.{k}" if path else str(k), fin)
                if bad is not None:
                    return bad
        return None
    if origin in (tuple, list, set, frozenset) or tp in (tuple, list):
        if not isinstance(value, (list, tuple)):
            return path, "Input should be a valid array", value
        if origin is tuple and args and args[-1] is not Ellipsis:
            items = args
        else:
            items = (args[0] if args else Any,) * len(value)
        for i, (a, v) in enumerate(zip(items, value)):
            bad = type_problem(a, v, f"{path}.{i}", finite)
            if bad is not None:
                return bad
        return None
    if origin is dict or tp is dict:
        if not isinstance(value, dict):
            return path, "Input should be a valid table", value
        vt = args[1] if len(args) == 2 else Any
        for k, v in value.items():
            bad = type_problem(vt, v, f"{path}.{k}" if path else str(k), finite)
            if bad is not None:
                return bad
        return None
    checks = {
        bool: lambda v: isinstance(v, bool),
        int: lambda v: isinstance(v, int) and not isinstance(v, bool),
        float: lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
        str: lambda v: isinstance(v, str),
        Path: lambda v: isinstance(v, (str, Path)),
    }
    if tp in checks and not checks[tp](value):
        return path, f"Input should be a valid {_kind(tp)}", value
    if tp is float and finite and isinstance(value, float) and not math.isfinite(value):
        return path, "Input should be a finite number", value
    return None


def validate(model: type[M], data: dict[str, Any], source: str = "<config>") -> M:
    """Build ``model`` from plain data (a TOML file's tables, dotted overrides); raise a one-line
    :class:`ConfigError` naming the field path and the value. Types are checked strictly first
    (:func:`type_problem`), then the model validates ranges and its own rules."""
    bad = type_problem(model, data)
    if bad is not None:
        path, msg, value = bad
        raise ConfigError(f"{source}: {path or '<root>'}: {msg} (got {_short(value)})")
    try:
        return model.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_format_error(source, err)) from None


def _dotted_get(data: Any, dotted: str) -> tuple[bool, Any]:
    node = data
    for p in dotted.split("."):
        if isinstance(node, dict):
            if p not in node:
                return False, None
            node = node[p]
        elif hasattr(node, p):
            node = getattr(node, p)
        else:
            return False, None
    return True, node


def set_elsewhere(model: type, fields: dict[str, str]) -> Any:
    """``model`` (a pydantic model or a dataclass of a library) as the type of a config field, less the
    ``fields`` that the code holding it sets itself: ``{dotted field inside model: where it comes from}``.
    A file that gives one of them is a one-line error naming both; dumps leave them out, so that a
    resolved config shows only what it can set."""
    default = model()

    def refuse(data: Any) -> Any:
        for dotted, source in fields.items():
            if isinstance(data, dict):
                given, _ = _dotted_get(data, dotted)
            else:  # an instance built in code: whatever differs from the default would be lost
                given = _dotted_get(data, dotted) != _dotted_get(default, dotted)
            if given:
                raise ValueError(f"{dotted} is not set here: it comes from {source}")
        return data

    def drop(value: Any, handler) -> Any:
        out = handler(value)
        for dotted in fields:
            *parents, last = dotted.split(".")
            node = out
            for p in parents:
                node = node.get(p) if isinstance(node, dict) else None
            if isinstance(node, dict):
                node.pop(last, None)
        return out

    return Annotated[model, BeforeValidator(refuse), WrapSerializer(drop)]


def set_dotted(data: dict[str, Any], dotted: str, value: Any) -> dict[str, Any]:
    """Return a copy of nested ``data`` with ``a.b.c = value`` (creating tables as needed)."""
    out = dict(data)
    node = out
    parts = dotted.split(".")
    for p in parts[:-1]:
        child = node.get(p, {})
        if not isinstance(child, dict):
            raise ConfigError(f"{dotted}: '{p}' is not a table")
        node[p] = dict(child)
        node = node[p]
    node[parts[-1]] = value
    return out


def read_toml(path: str | Path) -> dict[str, Any]:
    """The tables of a TOML file; a missing or malformed file is a one-line :class:`ConfigError`."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such file")
    try:
        return tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ConfigError(f"{path}: not valid TOML: {err}") from None


def load_toml(model: type[M], path: str | Path, overrides: dict[str, Any] | None = None) -> M:
    """Read a TOML file into ``model``; ``overrides`` maps dotted paths to values applied on top."""
    data = read_toml(path)
    for k, v in (overrides or {}).items():
        data = set_dotted(data, k, v)
    return validate(model, data, str(path))


def dump_toml(model: BaseModel) -> str:
    """The resolved config as TOML (infinite floats and None dropped, as TOML has no null)."""
    import tomli_w

    def clean(v):
        if isinstance(v, dict):
            return {
                k: clean(x)
                for k, x in v.items()
                if x is not None and not (isinstance(x, float) and math.isinf(x))
            }
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        return v

    return tomli_w.dumps(clean(model.model_dump(mode="json")))


Backend = Literal["sim", "real", "replay"]
