"""The fault matrix (``spr faults matrix``): every fault of a sweep file run once on a lot, and a table of
what the robot made of each.

The shipped matrix is ``scenarios/sweeps/fault_matrix.toml``: the tiny lot, one run per fault (a
``faults`` axis whose values are whole ``[[faults]]`` lists) and a baseline run without any. It runs as a
sweep (:func:`sim.sweep.runner.run_sweep`: parallel, resumable, each run in its own process, a crash
recorded as a failed row), then :func:`write_matrix` turns ``results.csv`` into ``matrix.md`` and
``matrix.csv``: per fault the reaction, its delay, the time to a standstill or the time spent degraded,
whether the patrol completed, what the map lost against the baseline, and a verdict:

* a fault that takes away what a protection needs (set-points, the obstacle-stop LiDAR, the steering
  feedback) passes with a stop (latched or not) within ``MAX_REACTION`` [s] of its start;
* any other fault passes with a stop or a run that completed and reported it (a degraded mode, or the
  fault in the log);
* a run that crashed fails.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path

from robot.faults import FaultConfig
from sim.runs.outputs import atomic_write_text
from sim.scenario import SCENARIOS_DIR
from sim.sweep.results import latest_by_key, read_rows

MATRIX = SCENARIOS_DIR / "sweeps" / "fault_matrix.toml"
MAX_REACTION = 0.5
"""[s] the longest a stop may take to begin after a fault that takes away what a protection needs"""

COLUMNS = (
    "fault",
    "expected",
    "reaction",
    "reaction_s",
    "stop_s",
    "degraded_s",
    "completed",
    "stopped_by",
    "markings_recall_lost",
    "spots_lost",
    "occupancy_accuracy_lost",
    "reason",
    "verdict",
)


def must_stop(faults: list[FaultConfig]) -> bool:
    """The faults that leave a protection without its input: command loss, and the obstacle-stop LiDAR
    or the steering feedback lost (a blackout, NaN or frozen readings)."""
    return any(
        f.what == "command_loss"
        or (f.sensor in ("lidar", "steering") and f.what in ("blackout", "nan", "stuck"))
        for f in faults
    )


def _label(faults: list[FaultConfig]) -> str:
    return " + ".join(f.label() for f in faults) or "none (baseline)"


def _lost(base, value):
    return None if base is None or value is None else base - value


def matrix_rows(rows: list[dict], axis: str = "faults") -> list[dict]:
    """One row per fault of the sweep's ``results.csv`` rows (see the module doc for the columns)."""
    parsed = [(r, [FaultConfig.model_validate(f) for f in (r.get(axis) or [])]) for r in rows]
    base = next((r for r, faults in parsed if not faults and r["status"] == "ok"), None)
    out = []
    for r, faults in sorted(parsed, key=lambda p: p[0]["index"]):
        stop = must_stop(faults)
        row = {
            "fault": _label(faults),
            "expected": f"stop within {MAX_REACTION:g} s" if stop else "stop, or completed and reported",
            "reaction": r.get("faults.reaction"),
            "reaction_s": r.get("faults.reaction_s"),
            "stop_s": r.get("faults.stop_s"),
            "degraded_s": r.get("faults.degraded_s"),
            "completed": r.get("run.patrol_completed"),
            "stopped_by": r.get("run.stopped_by"),
            "markings_recall_lost": _lost(base and base.get("markings.recall"), r.get("markings.recall")),
            "spots_lost": _lost(base and base.get("spots.overall.tp"), r.get("spots.overall.tp")),
            "occupancy_accuracy_lost": _lost(
                base and base.get("occupancy.overall.accuracy"), r.get("occupancy.overall.accuracy")
            ),
            "reason": r.get("faults.reason") or (r.get("error") if r["status"] != "ok" else ""),
        }
        row["verdict"] = _verdict(r, faults, row, stop)
        out.append(row)
    return out


def _verdict(r: dict, faults: list[FaultConfig], row: dict, stop: bool) -> str:
    if r["status"] != "ok":
        return "FAIL: crashed"
    if not faults:
        return "baseline"
    stopped = row["reaction"] in ("stop", "latched stop")
    if stop:
        if not stopped:
            return "FAIL: no stop"
        if row["reaction_s"] is None or row["reaction_s"] > MAX_REACTION + 1e-9:
            return f"FAIL: stop after {row['reaction_s']} s"
        return "pass"
    if stopped:
        return "pass"
    if not row["completed"]:
        return "FAIL: did not complete"
    if row["reaction"] in (None, "none"):
        return "FAIL: not reported"
    return "pass"


def _cell(v) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.3f}" if abs(v) < 10 else f"{v:.1f}"
    return str(v).replace("|", "/")


def matrix_markdown(rows: list[dict]) -> str:
    head = (
        "| fault | expected | reaction | after [s] | standstill [s] | degraded [s] | completed | "
        "ended by | Δ marking recall | Δ spots | Δ occupancy acc. | verdict |"
    )
    lines = [
        "# Fault matrix",
        "",
        "Every fault once on the lot of the sweep, from its start time; reactions, standstill and degraded "
        "time are counted from the fault's start; Δ: what the map lost against the baseline run.",
        "",
        head,
        "|" + " --- |" * 12,
    ]
    for r in rows:
        cells = [r[c] for c in COLUMNS if c != "reason"]
        lines.append("| " + " | ".join(_cell(v) for v in cells) + " |")
    lines += ["", "## Reasons", ""]
    lines += [f"- {r['fault']}: {r['reason'] or '–'}" for r in rows]
    passed = sum(r["verdict"] in ("pass", "baseline") for r in rows)
    lines += ["", f"{passed} of {len(rows)} rows pass (the baseline included)."]
    return "\n".join(lines) + "\n"


def matrix_csv(rows: list[dict]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(COLUMNS), lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: "" if r[k] is None else r[k] for k in COLUMNS})
    return buf.getvalue()


def write_matrix(out: str | Path) -> list[dict]:
    """``matrix.md`` and ``matrix.csv`` from the fault sweep's ``results.csv`` in ``out``; the rows."""
    out = Path(out)
    rows = matrix_rows(list(latest_by_key(read_rows(out / "results.csv")).values()))
    atomic_write_text(out / "matrix.md", matrix_markdown(rows))
    atomic_write_text(out / "matrix.csv", matrix_csv(rows))
    return rows
