"""The gain search of ``spr tune``: a grid or optuna over a loop's PID gains, each candidate scored by a
closed-loop trial."""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from robot.config import PidConfig, RobotConfig
from sim.tune.trials import Loop, Score, evaluate, plan_for

# --------------------------------------------------------------------------------------------- search
TUNED = {"speed": ("kp", "ki"), "steering": ("kp", "ki", "kd")}
"""Gains the search varies per loop (the speed loop, a current loop on a big inertia, needs no D)."""


SPAN = 10.0
"""Each gain is searched on a log scale over [min(start, default) / SPAN, max(start, default) · SPAN], where
default is the gain of the shipped ``ControlConfig``: the box always holds both the start and a known-good
point, so a search from poor gains can reach good ones."""


@dataclass
class Trial:
    number: int
    gains: PidConfig
    score: Score


@dataclass
class TuneResult:
    loop: str
    start: Trial
    best: Trial
    trials: list[Trial] = field(default_factory=list)


def _bounds(loop: Loop, base: PidConfig) -> dict[str, tuple[float, float]]:
    from robot.config import ControlConfig

    default = getattr(ControlConfig(), loop)
    out = {}
    for name in TUNED[loop]:
        vals = [v for v in (getattr(base, name), getattr(default, name)) if v > 0]
        out[name] = (min(vals) / SPAN, max(vals) * SPAN)
    return out


def grid_candidates(loop: Loop, base: PidConfig, trials: int) -> list[dict[str, float]]:
    """A log-spaced grid with about ``trials`` points over the search bounds."""
    bounds = _bounds(loop, base)
    n = max(2, int(math.floor(trials ** (1.0 / len(bounds)) + 1e-9)))
    axes = [np.geomspace(lo, hi, n) for lo, hi in bounds.values()]
    grid = [dict(zip(bounds, map(float, combo))) for combo in itertools.product(*axes)]
    if len(grid) > trials:  # fewer trials than the smallest grid: an even subset of it
        grid = [grid[i] for i in np.unique(np.round(np.linspace(0, len(grid) - 1, trials)).astype(int))]
    return grid


def tune(
    cfg: RobotConfig,
    loop: Loop,
    method: Literal["grid", "optuna"] = "grid",
    trials: int = 16,
    seed: int = 0,
    short: bool = False,
    progress=None,
    raw_steps: bool = False,
) -> TuneResult:
    """Search the gains of ``loop`` starting from ``cfg.control.<loop>``; trial 0 is the start gains."""
    plan = plan_for(loop, short, raw_steps)
    base: PidConfig = getattr(cfg.control, loop)
    tick = progress or (lambda trial: None)

    def run(number: int, values: dict[str, float]) -> Trial:
        gains = base.model_copy(update=values)
        sc, _ = evaluate(cfg, loop, gains, plan, seed)
        tr = Trial(number, gains, sc)
        tick(tr)
        return tr

    start = run(0, {})
    done = [start]
    if method == "grid":
        for i, values in enumerate(grid_candidates(loop, base, trials), start=1):
            done.append(run(i, values))
    elif method == "optuna":
        try:
            import optuna
        except ImportError as err:  # pragma: no cover - optuna is in the 'tune' extra
            raise RuntimeError('optuna is not installed: pip install ".[tune]"') from err
        optuna.logging.set_verbosity(optuna.logging.WARNING)
        bounds = _bounds(loop, base)
        study = optuna.create_study(direction="minimize", sampler=optuna.samplers.TPESampler(seed=seed))
        study.enqueue_trial({k: min(max(getattr(base, k), lo), hi) for k, (lo, hi) in bounds.items()})

        def objective(tr) -> float:
            values = {k: tr.suggest_float(k, lo, hi, log=True) for k, (lo, hi) in bounds.items()}
            t = run(len(done), values)
            done.append(t)
            return t.score.cost

        study.optimize(objective, n_trials=trials)
    else:
        raise ValueError(f"unknown method {method!r}: expected grid or optuna")
    best = min(done, key=lambda t: t.score.cost)
    return TuneResult(loop, start, best, done)
