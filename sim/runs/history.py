"""The outputs of repeated patrols, the same for the twin (``spr patrol``) and the robot
(``spr robot patrol``): what each patrol leaves for the inspection, and the files of the history.

* :class:`LrfBeside` — the vertical LRF's inspector of one patrol: the stack's own when its occupancy
  uses the laser, else one fed beside the stack after every tick (the same-vehicle comparison needs
  the laser points of every spot's vehicle whatever the occupancy source);
* :func:`patrol_data` — a stack snapshot and that inspector as :class:`mapping.history.PatrolData`;
* :func:`write_patrol` — ``patrol_<k>/map.geojson`` and ``lrf_points.npz`` (object points, ground cells
  and guideline-map segments in that patrol's map frame);
* :func:`write_history` — ``occupancy.csv`` (spot × patrol states), ``violations.csv`` (long-term
  parking), ``map.geojson`` (patrol 0's markings and path, the reference spots with ``history``),
  ``occupancy.png`` and ``report.md``. Ground-truth columns, lines and sections appear only when the
  twin passes its :class:`GroundTruth`.
"""

from __future__ import annotations

import csv
import io
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mapping import geojson
from mapping.geo import LocalProjection
from mapping.history import HistoryConfig, Inspection, PatrolData
from mapping.laser_inspection import InspectionConfig, LrfInspector
from mapping.patrols import transform_xy
from sim.runs.outputs import atomic_write_bytes, atomic_write_text

SYMBOLS = {"empty": "■", "occupied": "●", "continuing": "↓"}


# ------------------------------------------------------------------------------------------ one patrol
class LrfBeside:
    """The LRF inspector of one patrol; pass :meth:`after_step` as the loop's after-tick hook."""

    def __init__(self) -> None:
        self._own: LrfInspector | None = None
        self.seconds = 0.0  # [s] wall time spent feeding it

    def after_step(self, frame, stack) -> None:
        """Feed the frame's vertical-LRF scan at the stack's pose, unless the stack keeps an inspector."""
        if stack.inspector is not None or frame.lrf is None:
            return
        if self._own is None:
            self._own = LrfInspector(InspectionConfig())
        t0 = time.perf_counter()
        self._own.add(frame.lrf, stack.pose)
        self.seconds += time.perf_counter() - t0

    def inspector(self, stack) -> LrfInspector:
        """The stack's inspector, else the one fed here, else an empty one (no scan arrived)."""
        return stack.inspector or self._own or LrfInspector(InspectionConfig())


def patrol_data(snapshot, inspector: LrfInspector) -> PatrolData:
    """What a patrol's :class:`robot.stack.StackSnapshot` and LRF inspector leave for the inspection."""
    return PatrolData(
        snapshot.segments, snapshot.spots, snapshot.vehicles, inspector.object_points(), inspector
    )


def write_patrol(folder: Path, map_text: str, data: PatrolData) -> None:
    """``folder``/map.geojson (the patrol's own map) and lrf_points.npz."""
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write_text(folder / "map.geojson", map_text)
    ins = data.inspector
    ground = ins.ground_cells() if ins is not None else np.zeros((0, 2))
    marks = ins.markings_array() if ins is not None else np.zeros((0, 5))
    buf = io.BytesIO()
    np.savez_compressed(buf, object_points=data.lrf_points, ground_cells=ground, markings=marks)
    atomic_write_bytes(folder / "lrf_points.npz", buf.getvalue())


# ------------------------------------------------------------------------------------------ the history
@dataclass(frozen=True)
class Schedule:
    """When the patrols ran: ``times_s`` [s] (since midnight when ``time_of_day``, else on any clock,
    e.g. a log's Unix time) and their ``labels`` in tables."""

    times_s: tuple[float, ...]
    labels: tuple[str, ...]
    time_of_day: bool = True


@dataclass(frozen=True)
class GroundTruth:
    """The twin's side of the outputs: reference spot → GT spot id (``match``), the GT states per spot
    id (``states``), and the scores of :func:`sim.eval.history.history_metrics` (``metrics``)."""

    match: dict[int, str]
    states: dict[str, list[str]]
    metrics: dict


def occupancy_csv(ins: Inspection, schedule: Schedule, gt: GroundTruth | None = None) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    gt_col = ["gt_spot"] if gt is not None else []
    w.writerow(["spot", *gt_col, "type"] + [f"p{k}@{t}" for k, t in enumerate(schedule.labels)])
    for s, row in enumerate(ins.states):
        gt_cell = [gt.match.get(s, "")] if gt is not None else []
        w.writerow([f"s{s}", *gt_cell, ins.ref_types[s], *row])
    return buf.getvalue()


def violations_csv(ins: Inspection, schedule: Schedule, gt: GroundTruth | None = None) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    gt_col = ["gt_spot"] if gt is not None else []
    w.writerow(
        ["spot", *gt_col, "since_patrol", "since_time", "flagged_patrol", "flagged_time", "patrols_seen"]
        + ["parked_h"]
    )
    for v in ins.violations:
        gt_cell = [gt.match.get(v.spot, "")] if gt is not None else []
        w.writerow(
            [
                f"s{v.spot}",
                *gt_cell,
                v.since_patrol,
                schedule.labels[v.since_patrol],
                v.flagged_patrol,
                schedule.labels[v.flagged_patrol],
                v.patrols,
                f"{v.duration_s / 3600:.2f}",
            ]
        )
    return buf.getvalue()


def map_geojson(ins: Inspection, data: list[PatrolData], proj: LocalProjection, path: np.ndarray) -> dict:
    """Patrol 0's markings, the reference spots with ``history`` (``occupied`` = last patrol), the last
    patrol's vehicles (in patrol 0's frame), patrol 0's path ((N, 3): t, x, y [m])."""
    feats = []
    for i, s in enumerate(data[0].segments):
        feats.append(
            geojson.marking_feature(f"m{i}", s.p0, s.p1, s.width, "white", proj, support=int(s.support))
        )
    last = len(ins.states[0]) - 1 if ins.states else 0
    for i, poly in enumerate(ins.ref_polygons):
        feats.append(
            geojson.spot_feature(
                f"s{i}",
                poly,
                ins.ref_types[i],
                ins.states[i][last] != "empty",
                proj,
                entrance=ins.ref_entrances[i],
                confidence=ins.confidence[last][i],
                history=ins.states[i],
                first_patrol=ins.first_seen[i],
            )
        )
    for i, v in enumerate(data[-1].vehicles):
        feats.append(geojson.vehicle_feature(f"v{i}", transform_xy(ins.to_ref[-1], v.corners()), proj))
    if len(path) >= 2:
        step = max(1, len(path) // 2000)
        feats.append(geojson.path_feature("path", path[::step, 1:3], proj))
    return geojson.feature_collection(feats, proj)


def state_table(ins: Inspection, labels, gt: GroundTruth | None = None) -> str:
    """The paper's spot × patrol table (■ empty, ● occupied, ↓ continuing); with ground truth, rows
    named by GT spot and wrong cells marked ✗ with the truth."""
    lines = ["| spot | " + " | ".join(labels) + " |", "|" + "---|" * (len(labels) + 1)]
    for s, row in enumerate(ins.states):
        sid = gt.match.get(s) if gt is not None else None
        cells = []
        for k, st in enumerate(row):
            cell = SYMBOLS[st]
            if sid is not None and gt.states[sid][k] != st:
                cell += f" ✗({SYMBOLS[gt.states[sid][k]]})"
            cells.append(cell)
        lines.append(f"| {sid or f's{s}'} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def occupancy_plot(ins: Inspection, schedule: Schedule, gt: GroundTruth | None = None) -> bytes:
    """Occupied and continuing spots per patrol over time (PNG), beside the truth when given."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.asarray(schedule.times_s, float)
    hours = t / 3600 if schedule.time_of_day else (t - t[0]) / 3600
    series = [("map", ins.states, "-o")]
    if gt is not None:
        series.append(("ground truth", list(gt.states.values()), "--s"))
    fig, ax = plt.subplots(figsize=(6, 3.2), dpi=110)
    for name, states, style in series:
        occ = [sum(r[k] != "empty" for r in states) for k in range(len(hours))]
        cont = [sum(r[k] == "continuing" for r in states) for k in range(len(hours))]
        ax.plot(hours, occ, style, label=f"occupied ({name})")
        ax.plot(hours, cont, style, alpha=0.6, label=f"continuing ({name})")
    ax.set_xlabel("time of day [h]" if schedule.time_of_day else "time since the first patrol [h]")
    ax.set_ylabel("spots")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


def long_term_rule(cfg: HistoryConfig) -> str:
    """The long-term parking limit in words."""
    rule = f"≥ {cfg.long_term_patrols} patrols"
    return rule + (f" or > {cfg.long_term_s / 3600:.1f} h" if cfg.long_term_s else "")


def alignment_cell(al) -> str:
    """A patrol's alignment to the one before: dx, dy [m], dyaw [deg], residual [m]."""
    if al is None:
        return "reference"
    cell = f"{al.pose.x:+.3f}, {al.pose.y:+.3f}, {math.degrees(al.pose.yaw):+.2f}, {al.residual:.3f}"
    return cell + ("" if al.ok else " (failed: identity used)")


def report_md(
    title: str,
    intro: list[str],
    patrols: tuple[list[str], list[list[str]]],
    ins: Inspection,
    schedule: Schedule,
    summary: dict,
    gt: GroundTruth | None = None,
) -> str:
    """``report.md``: ``intro`` lines, the patrols table (caller's columns + the alignment), the
    spot × patrol table, the plot, the same-vehicle comparisons, long-term parking. ``summary`` is
    :func:`mapping.history.summary` of ``ins``."""
    head, rows = patrols
    lines = [f"# {title}", "", *intro, "", "## Patrols", ""]
    lines.append("| " + " | ".join([*head, "alignment dx, dy [m], dyaw [deg], residual [m]"]) + " |")
    lines.append("|" + "---|" * (len(head) + 1))
    for row, al in zip(rows, ins.alignments):
        lines.append("| " + " | ".join([*row, alignment_cell(al)]) + " |")
    wrong = "; ✗(truth) where wrong" if gt is not None else ""
    lines += [
        "",
        f"## Spot × patrol (■ empty, ● occupied, ↓ continuing{wrong})",
        "",
        state_table(ins, schedule.labels, gt),
        "",
        "![occupancy over time](occupancy.png)",
        "",
        "## Same-vehicle comparison",
        "",
    ]
    if gt is not None:
        for kind, v in gt.metrics["same_vehicle_distance"].items():
            if v["n"]:
                lines.append(
                    f"- GT {kind} vehicle: {v['n']} comparisons, mean nearest-point distance mean "
                    f"{v['mean_m']:.3f} m (min {v['min_m']:.3f}, max {v['max_m']:.3f}); "
                    f"{v['by_footprint']} decided on footprints, {v['unknown']} undecidable (too few points)"
                )
            elif v["unknown"]:
                lines.append(f"- GT {kind} vehicle: {v['unknown']} comparisons undecidable (too few points)")
    else:
        for verdict, v in summary["comparisons"].items():
            if not isinstance(v, dict) or not v["n"]:
                continue
            text = f"- {verdict}: {v['n']} comparisons"
            if v["mean_distance_m"] is not None:
                text += (
                    f", mean nearest-point distance {v['mean_distance_m']:.3f} m "
                    f"(max {v['max_distance_m']:.3f})"
                )
            if v["by_footprint"]:
                text += f"; {v['by_footprint']} decided on footprints"
            lines.append(text)
    name = (lambda s: gt.match.get(s, f"s{s}")) if gt is not None else (lambda s: f"s{s}")
    undecided = [
        (s, k, c.reason)
        for s, row in enumerate(ins.comparisons)
        for k, c in enumerate(row)
        if c is not None and c.verdict == "unknown"
    ]
    for s, k, why in undecided[:20]:
        lines.append(f"- {name(s)} at patrol {k}: the data cannot tell — {why}; taken as continuing")
    lines += ["", "## Long-term parking", ""]
    if not ins.violations:
        lines.append("none")
    for v in ins.violations:
        lines.append(
            f"- {name(v.spot)}: seen in {v.patrols} patrols since {schedule.labels[v.since_patrol]}, "
            f"flagged at patrol {v.flagged_patrol}"
        )
    return "\n".join(lines) + "\n"


def write_history(
    folder: Path,
    ins: Inspection,
    data: list[PatrolData],
    schedule: Schedule,
    proj: LocalProjection,
    path: np.ndarray,
    report: str,
    gt: GroundTruth | None = None,
) -> None:
    """occupancy.csv, violations.csv, map.geojson, occupancy.png and ``report`` as report.md."""
    atomic_write_text(folder / "occupancy.csv", occupancy_csv(ins, schedule, gt))
    atomic_write_text(folder / "violations.csv", violations_csv(ins, schedule, gt))
    atomic_write_text(folder / "map.geojson", geojson.dumps(map_geojson(ins, data, proj, path)))
    atomic_write_bytes(folder / "occupancy.png", occupancy_plot(ins, schedule, gt))
    atomic_write_text(folder / "report.md", report)
