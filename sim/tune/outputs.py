"""What ``spr tune`` writes: the best gains as a robot-config TOML snippet, the trials table and the
step-response plot."""

from __future__ import annotations

import csv
import math
from pathlib import Path

from robot.config import PidConfig, RobotConfig
from sim.tune.search import TUNED, Trial, TuneResult
from sim.tune.trials import Loop, Score, TestPlan, Trace, best_response, evaluate, plan_for


# --------------------------------------------------------------------------------------------- outputs
def gains_toml(loop: Loop, gains: PidConfig) -> str:
    """The ``[control.<loop>]`` snippet for a robot config (load with ``robot.config.load_toml``)."""
    import tomli_w

    data = {k: v for k, v in gains.model_dump().items() if not (isinstance(v, float) and math.isinf(v))}
    return tomli_w.dumps({"control": {loop: data}})


def write_trials_csv(path: Path, result: TuneResult) -> None:
    names = TUNED[result.loop]
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        cols = list(Score(0.0, None, 0.0, 0.0).row())
        w.writerow(["trial", *names, *cols, "failed"])
        for tr in result.trials:
            row = tr.score.row()
            w.writerow(
                [
                    tr.number,
                    *(f"{getattr(tr.gains, n):.6g}" for n in names),
                    *(f"{row[c]:.6g}" for c in cols),
                    int(tr.score.failed),
                ]
            )


def plot_step_response(
    path: Path, loop: Loop, traces: dict[str, Trace], plan: TestPlan, best: Trace | None = None
) -> None:
    """Start vs tuned: the step (left) and the profile (right), reference dashed; ``best`` (the plant's
    limit, :func:`best_response`) dotted on the profile."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scale, unit = (1.0, "m/s") if loop == "speed" else (180.0 / math.pi, "deg")
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for ax, (lo, hi) in zip(axes, ((0.0, plan.step_hold), (plan.step_hold, plan.duration))):
        first = next(iter(traces.values()))
        m = (first.t >= lo) & (first.t <= hi)
        ax.plot(first.t[m], first.ref[m] * scale, "k--", lw=1, label="set-point")
        for name, tr in traces.items():
            m = (tr.t >= lo) & (tr.t <= hi)
            ax.plot(tr.t[m], tr.y[m] * scale, lw=1.3, label=name)
        if best is not None and lo >= plan.step_hold:
            m = best.t >= lo
            ax.plot(
                best.t[m],
                best.y[m] * scale,
                ":",
                color="0.35",
                lw=1.2,
                label="best the plant allows (rate limits, one period late)",
            )
            ax.legend(fontsize=8)
        ax.set_xlabel("t [s]")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel(f"{loop} [{unit}]")
    axes[0].set_title("step")
    axes[1].set_title("profile")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_outputs(
    out: Path,
    cfg: RobotConfig,
    result: TuneResult,
    short: bool = False,
    seed: int = 0,
    raw_steps: bool = False,
) -> dict[str, Path]:
    """gains.toml, trials.csv, step_response.png in ``out`` (atomic per file is not needed: new folder)."""
    out.mkdir(parents=True, exist_ok=True)
    loop = result.loop  # type: ignore[assignment]
    plan = plan_for(loop, short, raw_steps)
    paths = {"gains": out / "gains.toml", "trials": out / "trials.csv", "plot": out / "step_response.png"}
    note = ""
    if loop == "speed":
        st = cfg.control.steering
        note = f"# steering loop during the test: kp={st.kp!r} ki={st.ki!r} kd={st.kd!r}\n"
    test = "raw steps" if (loop == "speed" and not math.isfinite(plan.ramp)) else "standard"
    paths["gains"].write_text(
        f"# spr tune {loop}: best of {len(result.trials)} trials, cost {result.best.score.cost:.6g} "
        f"(start {result.start.score.cost:.6g}); test: {test}{', short' if short else ''}, seed {seed}; "
        f"profile RMSE {result.best.score.rmse:.4g} (floor {result.best.score.rmse_floor:.4g})\n"
        + note
        + gains_toml(loop, result.best.gains)
    )
    write_trials_csv(paths["trials"], result)

    def label(name: str, tr: Trial) -> str:
        g = tr.gains
        return f"{name}: kp {g.kp:.3g}, ki {g.ki:.3g}, kd {g.kd:.3g} (cost {tr.score.cost:.3g})"

    traces = {
        label("start", result.start): evaluate(cfg, loop, result.start.gains, plan, seed)[1],
        label("tuned", result.best): evaluate(cfg, loop, result.best.gains, plan, seed)[1],
    }
    plot_step_response(paths["plot"], loop, traces, plan, best_response(cfg, plan, result.best.gains))
    return paths
