"""Sweep files: a base scenario, axes over scenario fields by dotted path, seeds, repeats, metrics.

A sweep file is TOML, validated like a scenario (pydantic, one-line :class:`ConfigError` naming the field)::

    name = "ipm_pitch"
    job = "run"                    # run | drive | tune | "package.module:function"
    seed = 0                       # the sweep's seed: random axes and derived scenario seeds
    seeds = [1, 2]                 # scenario seeds, or a count (seeds = 3: derived from `seed`)
    repeats = 1                    # identical re-runs of every point and seed
    time_limit_s = 900.0           # [s] wall clock per run; past it the run is killed and recorded failed
    metrics = ["markings.recall", "spots.overall.f1"]   # dotted paths into the job's metrics dict

    [base]
    path = "../tiny.toml"          # relative to the sweep file, or a scenario name (tiny); optional
    [base.scenario]                # inline scenario values on top of (or instead of) the file
    duration_s = 60.0

    [[axes]]
    path = "robot.sensors.cameras.0.mount.pitch_deg"   # list items by index
    values = [-2.0, 0.0, 2.0]
    offset = true                  # values are added to the base scenario's value

    [[axes]]
    path = "lot.route_offset"
    range = { start = 1.5, stop = 3.0, num = 4 }       # or step = 0.5 (stop included when reached)

    [[axes]]
    path = "lot.occupancy"
    random = { distribution = "uniform", low = 0.2, high = 0.9, samples = 3 }

The runs are the cartesian product of all axes, times seeds, times repeats. Each run's parameters are
applied to the base scenario's *raw* data (as ``spr run --set`` does, so presets still apply) and the
result is validated; a run's key is a hash of its resolved scenario, job, options and repeat, so resuming
skips exactly the runs already recorded and a run gives the same result wherever it executes.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, Field, model_validator

from robot.config import ConfigError, Strict, dump_toml, read_toml, validate
from sim.scenario import SCENARIOS_DIR, Scenario, resolve_path


class RangeSpec(Strict):
    """``start`` to ``stop`` (inclusive when hit) in ``step`` increments, or ``num`` evenly spaced values."""

    start: float
    stop: float
    step: float | None = Field(None, description="increment (sign must reach stop)")
    num: int | None = Field(None, ge=1, le=100000, description="number of evenly spaced values")

    @model_validator(mode="after")
    def _one_of(self) -> RangeSpec:
        if (self.step is None) == (self.num is None):
            raise ValueError("give exactly one of step or num")
        if self.step is not None and (self.step == 0 or (self.stop - self.start) * self.step < 0):
            raise ValueError(f"step {self.step} does not go from {self.start} to {self.stop}")
        return self

    def values(self) -> list[float]:
        if self.num is not None:
            return [float(v) for v in np.linspace(self.start, self.stop, self.num)]
        n = int(math.floor((self.stop - self.start) / self.step + 1e-9)) + 1
        return [float(round(self.start + i * self.step, 12)) for i in range(n)]


class RandomSpec(Strict):
    """``samples`` draws from a distribution, from the sweep seed and the axis' position (reproducible)."""

    distribution: Literal["uniform", "loguniform", "normal", "integers", "choice"]
    samples: int = Field(ge=1, le=100000)
    low: float | None = None
    high: float | None = Field(
        None, description="uniform/loguniform/integers upper bound (integers: inclusive)"
    )
    mean: float | None = None
    std: float | None = Field(None, ge=0.0)
    choices: list[Any] | None = None

    @model_validator(mode="after")
    def _params(self) -> RandomSpec:
        d = self.distribution
        need = {
            "uniform": ("low", "high"),
            "loguniform": ("low", "high"),
            "integers": ("low", "high"),
            "normal": ("mean", "std"),
            "choice": ("choices",),
        }[d]
        missing = [k for k in need if getattr(self, k) is None]
        if missing:
            raise ValueError(f"{d} needs {', '.join(missing)}")
        if d in ("uniform", "loguniform", "integers") and self.high < self.low:
            raise ValueError(f"high {self.high} < low {self.low}")
        if d == "loguniform" and self.low <= 0:
            raise ValueError("loguniform needs low > 0")
        if d == "choice" and not self.choices:
            raise ValueError("choices is empty")
        return self

    def values(self, rng: np.random.Generator) -> list[Any]:
        n, d = self.samples, self.distribution
        if d == "uniform":
            return [float(v) for v in rng.uniform(self.low, self.high, n)]
        if d == "loguniform":
            return [float(v) for v in np.exp(rng.uniform(math.log(self.low), math.log(self.high), n))]
        if d == "normal":
            return [float(v) for v in rng.normal(self.mean, self.std, n)]
        if d == "integers":
            return [int(v) for v in rng.integers(int(self.low), int(self.high), n, endpoint=True)]
        return [self.choices[int(i)] for i in rng.integers(0, len(self.choices), n)]


class Axis(Strict):
    """One swept scenario field: grid ``values``, a ``range`` or ``random`` samples (exactly one)."""

    path: str = Field(min_length=1, description="dotted scenario field, list items by index")
    values: list[Any] | None = None
    range: RangeSpec | None = None
    random: RandomSpec | None = None
    offset: bool = Field(False, description="values are added to the base scenario's (numeric) value")
    label: str = Field("", description="column name in tables and plots (default: the path)")

    @model_validator(mode="after")
    def _one_kind(self) -> Axis:
        given = [k for k in ("values", "range", "random") if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError(
                f"axis {self.path!r}: give exactly one of values, range or random (got {given or 'none'})"
            )
        if self.values is not None and len(self.values) == 0:
            raise ValueError(f"axis {self.path!r} is empty")
        return self

    @property
    def name(self) -> str:
        return self.label or self.path


class BaseSpec(Strict):
    path: str | None = Field(None, description="scenario file (relative to the sweep file) or scenario name")
    scenario: dict[str, Any] = Field(
        default_factory=dict, description="inline scenario values (on top of path)"
    )


class SweepFile(Strict):
    name: str = "sweep"
    job: str = Field("run", description="run | drive | tune | package.module:function")
    job_options: dict[str, Any] = Field(default_factory=dict)
    seed: int = Field(0, ge=0, description="sweep seed: random axes, derived scenario seeds")
    seeds: list[int] | int | None = Field(None, description="scenario seeds, or a count derived from seed")
    repeats: int = Field(1, ge=1, le=1000)
    time_limit_s: float = Field(1800.0, gt=0.0, le=7 * 86400.0, description="[s] wall clock per run")
    metrics: list[str] = Field(
        default_factory=list, description="dotted metric paths (empty: the job's defaults)"
    )
    base: BaseSpec = BaseSpec()
    axes: list[Axis] = Field(default_factory=list)

    @model_validator(mode="after")
    def _check(self) -> SweepFile:
        if isinstance(self.seeds, int) and not 1 <= self.seeds <= 100000:
            raise ValueError(f"seeds: a count must be 1..100000, got {self.seeds}")
        if isinstance(self.seeds, list) and (not self.seeds or any(s < 0 for s in self.seeds)):
            raise ValueError("seeds: give at least one seed, all >= 0")
        names = [a.name for a in self.axes]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"axes: {dup[0]!r} appears twice")
        if any(a.path == "seed" for a in self.axes):
            raise ValueError("axes: sweep the scenario seed with `seeds`, not an axis")
        return self


@dataclass(frozen=True)
class RunSpec:
    """One run of a sweep: its key, position, parameter values, seed, repeat and resolved scenario."""

    key: str  # hash of the resolved scenario, job, options and repeat
    index: int
    params: dict[str, Any]  # axis name -> value (the value as given, not the offset sum)
    seed: int
    repeat: int
    scenario_toml: str  # resolved scenario (TOML): the key, and config.resolved.toml of the run
    scenario_data: dict  # raw scenario data the job validates again in its own process


@dataclass(frozen=True)
class Sweep:
    """A loaded sweep: the file's settings, where it came from and its expanded runs."""

    file: SweepFile
    source: str
    base_data: dict
    axis_values: dict[str, list[Any]]
    runs: tuple[RunSpec, ...]

    @property
    def metric_names(self) -> list[str]:
        from sim.sweep.jobs import default_metrics

        return list(self.file.metrics) or default_metrics(self.file.job)

    @property
    def param_names(self) -> list[str]:
        return [a.name for a in self.file.axes]

    def describe(self) -> dict:
        """What the report needs: names, axes (with values), metrics, job."""
        return {
            "name": self.file.name,
            "source": self.source,
            "job": self.file.job,
            "job_options": self.file.job_options,
            "params": self.param_names,
            "axes": [
                {"name": a.name, "path": a.path, "offset": a.offset, "values": self.axis_values[a.name]}
                for a in self.file.axes
            ],
            "metrics": self.metric_names,
            "seeds": sorted({r.seed for r in self.runs}),
            "repeats": self.file.repeats,
            "runs": len(self.runs),
            "time_limit_s": self.file.time_limit_s,
        }


# --------------------------------------------------------------------------------------------- paths
def _parts(dotted: str) -> list[str | int]:
    return [int(p) if p.lstrip("-").isdigit() else p for p in dotted.split(".")]


def check_path(full: dict, dotted: str, source: str) -> Any:
    """The value at ``dotted`` in the fully dumped base scenario; a one-line error naming the bad part."""
    node: Any = full
    where = "scenario"
    for p in _parts(dotted):
        if isinstance(node, dict):
            if p not in node:
                raise ConfigError(f"{source}: axis path {dotted!r}: no field {p!r} in {where}")
            node = node[p]
        elif isinstance(node, list):
            if not isinstance(p, int) or not -len(node) <= p < len(node):
                raise ConfigError(
                    f"{source}: axis path {dotted!r}: {where} is a list of {len(node)}, {p!r} is not an index"
                )
            node = node[p]
        else:
            raise ConfigError(f"{source}: axis path {dotted!r}: {where} is a value, not a table")
        where = f"{where}.{p}" if where != "scenario" else str(p)
    return node


def _model_in(annotation) -> type[BaseModel] | None:
    """The pydantic model inside a field's annotation (``X``, ``X | None``, ``tuple[X, ...]``)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    for arg in typing.get_args(annotation):
        m = _model_in(arg)
        if m is not None:
            return m
    return None


def _needs_full(model: type[BaseModel] | None) -> bool:
    return model is not None and any(f.is_required() for f in model.model_fields.values())


def set_path(raw: dict, full: dict, dotted: str, value: Any) -> dict:
    """Copy of the raw scenario data with ``dotted = value``. Tables missing from the raw data are created
    empty (so defaults and presets still apply, as with ``spr run --set``), except lists and tables whose
    model has required fields (``PidConfig``), which are filled from the full dump of the base first (so
    ``robot.sensors.cameras.0.mount.pitch_deg`` works on a file that never mentions cameras)."""
    out = copy.deepcopy(raw)
    node, fnode = out, full
    model: type[BaseModel] | None = Scenario
    parts = _parts(dotted)
    for p in parts[:-1]:
        fnode = fnode[p]
        if isinstance(p, str) and model is not None and p in model.model_fields:
            model = _model_in(model.model_fields[p].annotation)
        elif not isinstance(p, int):
            model = None
        if isinstance(node, dict) and (p not in node or not isinstance(node[p], (dict, list))):
            node[p] = copy.deepcopy(fnode) if isinstance(fnode, list) or _needs_full(model) else {}
        node = node[p]
    node[parts[-1]] = value
    return out


def scenario_key(scenario_toml: str, job: str, options: dict, repeat: int) -> str:
    blob = json.dumps(
        {"scenario": scenario_toml, "job": job, "options": options, "repeat": repeat},
        sort_keys=True,
        default=str,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def derive_seeds(sweep_seed: int, count: int) -> list[int]:
    """``count`` scenario seeds from the sweep seed (distinct, stable)."""
    ss = np.random.SeedSequence([sweep_seed, 0x5EED])
    return [int(s) for s in ss.generate_state(count, dtype=np.uint32) & 0x7FFFFFFF]


# --------------------------------------------------------------------------------------------- loading
def _base_raw(spec: BaseSpec, sweep_dir: Path, source: str) -> dict:
    data: dict = {}
    if spec.path is not None:
        p = Path(spec.path)
        if not p.is_absolute() and (sweep_dir / p).is_file():
            p = sweep_dir / p
        elif not p.is_file():
            p = resolve_path(spec.path)
        if not p.is_file():
            raise ConfigError(
                f"{source}: base.path: no such scenario {spec.path!r}"
                f" (looked in {sweep_dir} and {SCENARIOS_DIR})"
            )
        data = read_toml(p)
    return _merge(data, spec.scenario)


def _merge(a: dict, b: dict) -> dict:
    out = copy.deepcopy(a)
    for k, v in b.items():
        out[k] = (
            _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else copy.deepcopy(v)
        )
    return out


def axis_values(sweep: SweepFile) -> dict[str, list[Any]]:
    out = {}
    for i, a in enumerate(sweep.axes):
        if a.values is not None:
            out[a.name] = list(a.values)
        elif a.range is not None:
            out[a.name] = a.range.values()
        else:
            out[a.name] = a.random.values(np.random.default_rng([sweep.seed, 1000 + i]))
    return out


def build(sweep: SweepFile, source: str, sweep_dir: Path) -> Sweep:
    """Expand a validated sweep file into its runs (every run validated as a scenario)."""
    from sim.sweep.jobs import check_job

    check_job(sweep.job, source)
    raw = _base_raw(sweep.base, sweep_dir, source)
    base = validate(Scenario, raw, f"{source}: base")
    full = base.model_dump(mode="json")
    bases = {}
    for a in sweep.axes:
        bases[a.name] = check_path(full, a.path, source)
        if a.offset and not (isinstance(bases[a.name], (int, float)) and not isinstance(bases[a.name], bool)):
            raise ConfigError(
                f"{source}: axis {a.path!r}: offset needs a numeric field (base value {bases[a.name]!r})"
            )
    values = axis_values(sweep)
    for a in sweep.axes:
        if not values[a.name]:
            raise ConfigError(f"{source}: axis {a.path!r} is empty")
        if a.offset and any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in values[a.name]):
            raise ConfigError(f"{source}: axis {a.path!r}: offset values must be numbers")
    if sweep.seeds is None:
        seeds = [base.seed]
    elif isinstance(sweep.seeds, int):
        seeds = derive_seeds(sweep.seed, sweep.seeds)
    else:
        seeds = list(sweep.seeds)
    runs: list[RunSpec] = []
    names = [a.name for a in sweep.axes]
    options = dict(sweep.job_options)
    seen: dict[str, int] = {}
    for point in itertools.product(*(values[n] for n in names)):
        data = raw
        for a, v in zip(sweep.axes, point):
            data = set_path(data, full, a.path, bases[a.name] + v if a.offset else v)
        for seed in seeds:
            d = {**data, "seed": seed}
            label = ", ".join(f"{n}={v!r}" for n, v in zip(names, point)) or "base"
            sc = validate(Scenario, d, f"{source}: run ({label}, seed={seed})")
            toml = dump_toml(sc)
            for r in range(sweep.repeats):
                key = scenario_key(toml, sweep.job, options, r)
                if key in seen:
                    raise ConfigError(
                        f"{source}: run ({label}, seed={seed}) resolves to the same scenario as run "
                        f"{seen[key]} (duplicate axis values?)"
                    )
                seen[key] = len(runs)
                runs.append(RunSpec(key, len(runs), dict(zip(names, point)), seed, r, toml, d))
    return Sweep(sweep, source, raw, values, tuple(runs))


def load_sweep(path: str | Path) -> Sweep:
    """Read, validate and expand a sweep file."""
    path = Path(path)
    return build(validate(SweepFile, read_toml(path), str(path)), str(path), path.parent)


def sweep_from_dict(data: dict, source: str = "<sweep>", sweep_dir: str | Path = ".") -> Sweep:
    """A sweep from plain data (tests, scripts)."""
    return build(validate(SweepFile, data, source), source, Path(sweep_dir))
