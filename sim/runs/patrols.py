"""``spr patrol``: the patrols of a timeline, each a closed-loop run building its own map; then the
multi-patrol inspection of Wanayuth et al. (issue 7; DESIGN.md §10 last item, §11, §12).

1. :func:`plan` — the scenario's lot and :class:`sim.world.timeline.Timeline` (validated before anything runs).
2. :func:`simulate_patrol` — one patrol: the lot with that patrol's vehicles and sun in MuJoCo, the
   :class:`robot.stack.Stack` on its estimated pose, and beside it a :class:`mapping.laser_inspection.LrfInspector`
   fed with every vertical-LRF scan at the stack's pose (the laser inspection mode).
3. :func:`inspect` — patrol maps aligned to the one before by ICP on the line markings
   (:func:`mapping.patrols.align_maps`), chained into patrol 0's frame; reference spots = patrol 0's
   mapped spots plus those first seen later; per reference spot and patrol: occupancy from the chosen
   source (``camera``/``rgbd``: vehicle footprint tracks; ``lrf``: the laser inspection mode, laser
   alone: markings and spots from the LRF's paint returns, occupancy from its object points; ``fused``:
   the laser where it saw the spot, else the footprints), the laser points of its vehicle, the
   same-vehicle comparison, the state, long-term parking.
4. :func:`run_patrols` — everything into ``out``: ``occupancy.csv``, ``map.geojson`` (spots with
   ``history``), ``violations.csv``, ``metrics.json`` (state accuracy vs the GT timeline, long-term
   precision/recall, alignments, same-vehicle distances, per-patrol map scores), ``occupancy.png``,
   ``report.md`` and per patrol ``patrol_<k>/map.geojson``, ``groundtruth.geojson`` and ``lrf_points.npz``
   (the laser's object points, ground cells and guideline-map segments in that patrol's map frame).
"""

from __future__ import annotations

import csv
import io
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mapping import geojson
from mapping.geo import LocalProjection
from mapping.laser_inspection import InspectionConfig, LrfInspector, fuse, laser_only
from mapping.patrols import (
    Alignment,
    CompareConfig,
    Comparison,
    SpotObservation,
    align_local,
    align_maps,
    long_term,
    match_spots,
    segment_array,
    spot_histories,
    state_accuracy,
    transform_xy,
)
from perception.geometry import Pose2
from robot.config import ConfigError
from robot.stack import OCCUPANCY_SOURCES
from sim.scenario import Scenario, with_occupancy_source
from sim.world.timeline import PatrolPlan, Timeline, build_timeline, format_clock

SOURCES = tuple(OCCUPANCY_SOURCES)
SYMBOLS = {"empty": "■", "occupied": "●", "continuing": "↓"}


# ------------------------------------------------------------------------------------------ 1. plan
def plan(sc: Scenario) -> Timeline:
    """The timeline of ``sc`` (lot from its seed, changes from ``seed`` + 11); ConfigError on bad input."""
    from sim.world.lot import generate_lot

    lot_rng, _ = sc.rngs()
    if sc.layout_file:
        from sim.world.layout import lot_from_geojson

        lot = lot_from_geojson(sc.layout_file, sc.lot, lot_rng)
    else:
        lot = generate_lot(sc.lot, lot_rng)
    return build_timeline(
        lot,
        sc.timeline,
        sc.patrol.patrols,
        sc.patrol.interval_s,
        sc.origin.lat,
        np.random.default_rng([sc.seed, 11]),
        keep_route=bool(sc.layout_file),
    )


def patrol_scenario(sc: Scenario, p: PatrolPlan, source: str) -> Scenario:
    """The scenario of one patrol: the sun of its time of day; vehicle footprints, occupancy (and, for
    ``lrf``, no cameras) for ``source`` (:func:`sim.scenario.with_occupancy_source`)."""
    app = sc.appearance.model_copy(
        update={
            "randomize_sun": False,
            "sun_azimuth_deg": p.sun_azimuth_deg,
            "sun_elevation_deg": (p.sun_elevation_deg, p.sun_elevation_deg),
        }
    )
    return with_occupancy_source(sc, source).model_copy(update={"appearance": app, "seed": sc.seed})


# ------------------------------------------------------------------------------------------ 2. one patrol
@dataclass
class PatrolRecord:
    plan: PatrolPlan
    result: object  # sim.runs.patrol.RunResult
    inspector: LrfInspector


def simulate_patrol(sc: Scenario, p: PatrolPlan, seed_offset: int = 0, progress=None) -> PatrolRecord:
    """One closed-loop patrol of ``p.lot`` (:func:`sim.runs.patrol.simulate` on a given lot), with the LRF
    inspector fed at the stack's estimated pose: the stack's own (occupancy lrf/fused), else one fed
    here, since the laser points of every spot's vehicle are needed for the same-vehicle comparison
    whatever the occupancy source."""
    from sim.runs.patrol import simulate

    extra = {"inspector": None, "seconds": 0.0}

    def feed(frame, stack) -> None:
        if stack.inspector is not None or frame.lrf is None:
            return
        if extra["inspector"] is None:
            extra["inspector"] = LrfInspector(InspectionConfig())
        t0 = time.perf_counter()
        extra["inspector"].add(frame.lrf, stack.pose)
        extra["seconds"] += time.perf_counter() - t0

    result = simulate(sc, progress=progress, lot=p.lot, seed_offset=seed_offset, after_step=feed)
    inspector = result.stack.inspector or extra["inspector"] or LrfInspector(InspectionConfig())
    if extra["seconds"]:
        result.timing["lrf_inspection"] = extra["seconds"]
    return PatrolRecord(p, result, inspector)


# ------------------------------------------------------------------------------------------ 3. inspection
@dataclass(frozen=True)
class PatrolData:
    """What one patrol's run left for the inspection (all in that patrol's map frame)."""

    segments: tuple
    spots: tuple  # mapping.spots.Spot
    vehicles: tuple  # footprints with .corners() and .confidence
    lrf_points: np.ndarray  # (N,3) object points
    inspector: LrfInspector | None = None


@dataclass
class Inspection:
    alignments: list[Alignment | None]
    to_ref: list[Pose2]
    ref_polygons: list[np.ndarray]
    ref_types: list[str]
    ref_entrances: list[np.ndarray]
    first_seen: list[int]
    observations: list[list[SpotObservation]]
    confidence: list[list[float]]
    states: list[list[str]]
    comparisons: list[list[Comparison | None]]
    violations: list = field(default_factory=list)


def _axis(polygon: np.ndarray, entrance: np.ndarray) -> np.ndarray:
    a = np.asarray(polygon).mean(axis=0) - np.asarray(entrance).mean(axis=0)
    n = float(np.linalg.norm(a))
    return a / n if n > 1e-9 else np.array([1.0, 0.0])


def inspect(
    data: list[PatrolData], times_s: list[float], source: str, overlap: float, settings
) -> Inspection:
    """Align, match, observe, compare, classify (step 3 of the module docstring)."""
    from mapping.occupancy import occupancy, overlap_fractions

    aligns: list[Alignment | None] = [None]
    to_ref = [Pose2(0.0, 0.0, 0.0)]
    for k in range(1, len(data)):
        al = align_maps(data[k].segments, data[k - 1].segments)
        aligns.append(al)
        step = al.pose if al.ok else Pose2(0.0, 0.0, 0.0)
        to_ref.append(to_ref[k - 1].compose(step))
    ref_polys, ref_types, ref_ent, first = [], [], [], []
    for k, d in enumerate(data):
        polys = [s.polygon for s in d.spots]
        matched = (
            {j for _, j, _ in match_spots(ref_polys, polys, to_ref[k], min_iou=0.5)} if ref_polys else set()
        )
        for j, s in enumerate(d.spots):
            if j not in matched:
                ref_polys.append(transform_xy(to_ref[k], s.polygon))
                ref_types.append(s.type)
                ref_ent.append(transform_xy(to_ref[k], s.entrance))
                first.append(k)
    cmp_cfg = CompareConfig(threshold=settings.same_vehicle_m)
    obs, conf = [], []
    for k, d in enumerate(data):
        back = to_ref[k].inverse()
        local = [transform_xy(back, p) for p in ref_polys]
        local_ent = [transform_xy(back, e) for e in ref_ent]
        cam = occupancy(local, list(d.vehicles), overlap) if local else []
        if source in ("lrf", "fused"):
            laser = (
                d.inspector.occupancy(local, local_ent)
                if d.inspector is not None
                else [(None, 0.0)] * len(local)
            )
            occ = laser_only(laser) if source == "lrf" else fuse(cam, laser)
        else:
            occ = cam
        row, crow = [], []
        owners = overlap_fractions(local, list(d.vehicles)) if local else []
        for poly, ent, (o, c), (f, vi) in zip(local, local_ent, occ, owners):
            pts = (
                d.inspector.points_in(poly, d.lrf_points, ent)
                if d.inspector is not None
                else np.zeros((0, 3))
            )
            fp = transform_xy(to_ref[k], d.vehicles[vi].corners()) if vi >= 0 and f > overlap else None
            row.append(SpotObservation(bool(o), transform_xy(to_ref[k], pts), fp))
            crow.append(float(c))
        obs.append(row)
        conf.append(crow)
    # each comparison (k-1, k) after a local refinement on the markings around the spot
    segs_ref = [
        np.array([transform_xy(to_ref[k], s) for s in segment_array(d.segments)]).reshape(-1, 2, 2)
        for k, d in enumerate(data)
    ]
    for k in range(1, len(data)):
        for si, poly in enumerate(ref_polys):
            if not (obs[k][si].occupied and obs[k - 1][si].occupied) or len(obs[k][si].points) == 0:
                continue
            loc = align_local(segs_ref[k], segs_ref[k - 1], np.mean(poly, axis=0))
            if loc.ok:
                o = obs[k][si]
                obs[k][si] = SpotObservation(
                    o.occupied, o.points, o.footprint, transform_xy(loc.pose, o.points)
                )
    axes = [_axis(p, e) for p, e in zip(ref_polys, ref_ent)]
    states, comps = spot_histories(obs, axes, cmp_cfg)
    viol = long_term(states, times_s, settings.long_term_patrols, settings.long_term_s)
    return Inspection(aligns, to_ref, ref_polys, ref_types, ref_ent, first, obs, conf, states, comps, viol)


def gt_match(ins: Inspection, timeline: Timeline) -> dict[int, str]:
    """Reference spot index → GT spot id (IoU ≥ 0.5, one to one)."""
    gt = timeline.patrols[0].lot.spots
    pairs = match_spots([s.polygon for s in gt], ins.ref_polygons, None, min_iou=0.5)
    return {j: gt[i].id for i, j, _ in pairs}


def history_metrics(ins: Inspection, timeline: Timeline, match: dict[int, str]) -> dict:
    """§12 patrol history: per-spot per-patrol state accuracy on matched spots, long-term P/R, distances."""
    truth = timeline.states()
    pred = {match[s]: ins.states[s] for s in match}
    acc = state_accuracy(pred, truth)
    acc["gt_spots"] = len(truth)
    acc["matched_spots"] = len(match)
    acc["unmatched_reference_spots"] = len(ins.ref_polygons) - len(match)
    # long-term parking on GT spots: (spot, flagged patrol) keys
    times = [p.time_s for p in timeline.patrols]
    st = timeline.settings
    gt_ids = list(truth)
    gt_v = {
        (gt_ids[v.spot], v.flagged_patrol)
        for v in long_term([truth[s] for s in gt_ids], times, st.long_term_patrols, st.long_term_s)
    }
    pr_v = {(match[v.spot], v.flagged_patrol) for v in ins.violations if v.spot in match}
    tp = len(gt_v & pr_v)
    lt = {
        "tp": tp,
        "fp": len(pr_v - gt_v),
        "fn": len(gt_v - pr_v),
        "precision": tp / len(pr_v) if pr_v else (1.0 if not gt_v else 0.0),
        "recall": tp / len(gt_v) if gt_v else 1.0,
    }
    # same-vehicle distances split by what the GT says the pair was
    dist: dict[str, list[float]] = {"same": [], "different": []}
    unknown = {"same": 0, "different": 0}
    by_footprint = {"same": 0, "different": 0}  # laser points too few: decided on the footprints
    for s, sid in match.items():
        for k in range(1, len(timeline.patrols)):
            c = ins.comparisons[s][k]
            if c is None or truth[sid][k] == "empty" or truth[sid][k - 1] == "empty":
                continue
            kind = "same" if truth[sid][k] == "continuing" else "different"
            if c.verdict == "unknown":
                unknown[kind] += 1
            elif c.reason.startswith("footprints"):
                by_footprint[kind] += 1
            else:
                dist[kind].append(c.mean_distance)
    summary = {
        k: {
            "n": len(v),
            "unknown": unknown[k],
            "by_footprint": by_footprint[k],
            "mean_m": float(np.mean(v)) if v else None,
            "max_m": float(np.max(v)) if v else None,
            "min_m": float(np.min(v)) if v else None,
        }
        for k, v in dist.items()
    }
    return {"states": acc, "long_term": lt, "same_vehicle_distance": summary}


# ------------------------------------------------------------------------------------------ 4. outputs
def occupancy_csv(ins: Inspection, timeline: Timeline, match: dict[int, str]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(
        ["spot", "gt_spot", "type"] + [f"p{p.index}@{format_clock(p.time_s)}" for p in timeline.patrols]
    )
    for s, row in enumerate(ins.states):
        w.writerow([f"s{s}", match.get(s, ""), ins.ref_types[s]] + row)
    return buf.getvalue()


def violations_csv(ins: Inspection, timeline: Timeline, match: dict[int, str]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(
        [
            "spot",
            "gt_spot",
            "since_patrol",
            "since_time",
            "flagged_patrol",
            "flagged_time",
            "patrols_seen",
            "parked_h",
        ]
    )
    for v in ins.violations:
        t = timeline.patrols
        w.writerow(
            [
                f"s{v.spot}",
                match.get(v.spot, ""),
                v.since_patrol,
                format_clock(t[v.since_patrol].time_s),
                v.flagged_patrol,
                format_clock(t[v.flagged_patrol].time_s),
                v.patrols,
                f"{v.duration_s / 3600:.2f}",
            ]
        )
    return buf.getvalue()


def map_geojson(
    ins: Inspection, records_data: list[PatrolData], proj: LocalProjection, path: np.ndarray
) -> dict:
    """Patrol 0's markings, the reference spots with ``history`` (``occupied`` = last patrol), the last
    patrol's vehicles (in patrol 0's frame), patrol 0's path."""
    feats = []
    for i, s in enumerate(records_data[0].segments):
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
    for i, v in enumerate(records_data[-1].vehicles):
        feats.append(geojson.vehicle_feature(f"v{i}", transform_xy(ins.to_ref[-1], v.corners()), proj))
    if len(path) >= 2:
        step = max(1, len(path) // 2000)
        feats.append(geojson.path_feature("path", path[::step, 1:3], proj))
    return geojson.feature_collection(feats, proj)


def state_table(
    ins: Inspection, timeline: Timeline, match: dict[int, str], truth: dict[str, list[str]] | None = None
) -> str:
    """The paper's spot × patrol table (■ empty, ● occupied, ↓ continuing); wrong cells marked ✗ with the truth."""
    head = "| spot | " + " | ".join(format_clock(p.time_s) for p in timeline.patrols) + " |"
    lines = [head, "|" + "---|" * (len(timeline.patrols) + 1)]
    for s, row in enumerate(ins.states):
        sid = match.get(s)
        cells = []
        for k, st in enumerate(row):
            cell = SYMBOLS[st]
            if truth is not None and sid is not None and truth[sid][k] != st:
                cell += f" ✗({SYMBOLS[truth[sid][k]]})"
            cells.append(cell)
        lines.append(f"| {sid or f's{s}'} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def occupancy_plot(ins: Inspection, timeline: Timeline) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    hours = [p.time_s / 3600 for p in timeline.patrols]
    truth = timeline.states()
    fig, ax = plt.subplots(figsize=(6, 3.2), dpi=110)
    for name, states, style in (("map", ins.states, "-o"), ("ground truth", list(truth.values()), "--s")):
        occ = [sum(r[k] != "empty" for r in states) for k in range(len(hours))]
        cont = [sum(r[k] == "continuing" for r in states) for k in range(len(hours))]
        ax.plot(hours, occ, style, label=f"occupied ({name})")
        ax.plot(hours, cont, style, alpha=0.6, label=f"continuing ({name})")
    ax.set_xlabel("time of day [h]")
    ax.set_ylabel("spots")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


def report_md(sc: Scenario, timeline: Timeline, ins: Inspection, match, metrics: dict, source: str) -> str:
    h = metrics["history"]
    st, lt = h["states"], h["long_term"]
    lines = [
        f"# spr patrol — {sc.name}",
        "",
        f"{len(timeline.patrols)} patrols, occupancy source `{source}`, {len(ins.ref_polygons)} mapped spots "
        f"({st['matched_spots']} matched to {st['gt_spots']} ground-truth spots).",
        "",
        f"- per-spot per-patrol state accuracy: **{st['accuracy']:.3f}** over {st['n']} (spot, patrol) cells",
        f"- long-term parking (≥ {sc.timeline.long_term_patrols} patrols"
        + (f" or > {sc.timeline.long_term_s / 3600:.1f} h" if sc.timeline.long_term_s else "")
        + f"): precision {lt['precision']:.2f}, recall {lt['recall']:.2f} (TP {lt['tp']}, FP {lt['fp']}, FN {lt['fn']})",
        "",
        "## Patrols",
        "",
        "| patrol | time | sun az/el [deg] | sim / wall [s] | alignment dx, dy [m], dyaw [deg], residual [m] |",
        "|---|---|---|---|---|",
    ]
    for k, p in enumerate(timeline.patrols):
        r = metrics["patrols"][k]
        al = ins.alignments[k]
        a = (
            "reference"
            if al is None
            else f"{al.pose.x:+.3f}, {al.pose.y:+.3f}, {math.degrees(al.pose.yaw):+.2f}, {al.residual:.3f}"
            + ("" if al.ok else " (failed: identity used)")
        )
        lines.append(
            f"| {k} | {format_clock(p.time_s)} | {p.sun_azimuth_deg:.0f} / {p.sun_elevation_deg:.0f} | "
            f"{r['sim_time_s']:.0f} / {r['wall_time_s']:.0f} | {a} |"
        )
    lines += [
        "",
        "## Spot × patrol (■ empty, ● occupied, ↓ continuing; ✗(truth) where wrong)",
        "",
        state_table(ins, timeline, match, timeline.states()),
        "",
        "![occupancy over time](occupancy.png)",
        "",
        "## Same-vehicle comparison",
        "",
    ]
    for kind, v in h["same_vehicle_distance"].items():
        if v["n"]:
            lines.append(
                f"- GT {kind} vehicle: {v['n']} comparisons, mean nearest-point distance mean {v['mean_m']:.3f} m "
                f"(min {v['min_m']:.3f}, max {v['max_m']:.3f}); {v['by_footprint']} decided on footprints, "
                f"{v['unknown']} undecidable (too few points)"
            )
        elif v["unknown"]:
            lines.append(f"- GT {kind} vehicle: {v['unknown']} comparisons undecidable (too few points)")
    undecided = [
        (s, k, c.reason)
        for s, row in enumerate(ins.comparisons)
        for k, c in enumerate(row)
        if c is not None and c.verdict == "unknown"
    ]
    for s, k, why in undecided[:20]:
        lines.append(
            f"- {match.get(s, f's{s}')} at patrol {k}: the data cannot tell — {why}; taken as continuing"
        )
    lines += ["", "## Long-term parking", ""]
    if not ins.violations:
        lines.append("none")
    for v in ins.violations:
        lines.append(
            f"- {match.get(v.spot, f's{v.spot}')}: seen in {v.patrols} patrols since {format_clock(timeline.patrols[v.since_patrol].time_s)}, "
            f"flagged at patrol {v.flagged_patrol}"
        )
    return "\n".join(lines) + "\n"


@dataclass
class PatrolRun:
    timeline: Timeline
    inspection: Inspection
    metrics: dict
    files: list[str]
    records: list[PatrolRecord]


def run_patrols(sc: Scenario, out: str | Path, source: str = "fused", progress=None) -> PatrolRun:
    """Plan, run every patrol, inspect, write the outputs (atomically replacing ``out``)."""
    from robot.stack import map_collection
    from sim.runs.outputs import check_output_dir
    from sim.runs.patrol import score

    out = check_output_dir(out)
    timeline = plan(sc)  # every ConfigError before anything runs
    if source not in SOURCES:
        raise ConfigError(f"--occupancy-source: {source!r} is not one of {'|'.join(SOURCES)}")
    proj = LocalProjection(sc.origin.lat, sc.origin.lon)
    n = len(timeline.patrols)
    records = []
    for p in timeline.patrols:
        psc = patrol_scenario(sc, p, source)
        cb = None if progress is None else (lambda f, t, k=p.index: progress((k + f) / n, k, t))
        records.append(simulate_patrol(psc, p, p.index, cb))
    data = [
        PatrolData(
            r.result.snapshot.segments,
            r.result.snapshot.spots,
            r.result.snapshot.vehicles,
            r.inspector.object_points(),
            r.inspector,
        )
        for r in records
    ]
    maps = [geojson.dumps(map_collection(r.result.snapshot, proj)) for r in records]

    def per_patrol(r: PatrolRecord, sub: Path) -> dict:
        m = score(sub / "map.geojson", sub / "groundtruth.geojson", r.result)
        return {
            "time": format_clock(r.plan.time_s),
            "sim_time_s": r.result.sim_time,
            "wall_time_s": r.result.wall_time,
            "completed": bool(r.result.stack.done),
            "lrf_scans": r.inspector.scans,
            "lrf_object_points": int(len(r.inspector.object_points())),
            "spots": m["spots"]["overall"],
            "occupancy": m["occupancy"]["overall"],
            "localisation": m.get("localisation", {}).get("stack"),
            "timing_s": r.result.timing,
        }

    paths = records[0].result.snapshot.path[:, :3]
    ins, metrics, files = write_outputs(
        sc, timeline, data, maps, out, source, paths, lambda k, sub: per_patrol(records[k], sub)
    )
    return PatrolRun(timeline, ins, metrics, files, records)


def write_outputs(
    sc: Scenario,
    timeline: Timeline,
    data: list[PatrolData],
    maps: list[str],
    out: Path,
    source: str,
    path: np.ndarray,
    patrol_metrics,
) -> tuple[Inspection, dict, list[str]]:
    """Inspect ``data`` and write every output into ``out``; ``patrol_metrics(k, folder)`` scores patrol k."""
    from robot.config import dump_toml
    from sim.runs.outputs import atomic_write_bytes, atomic_write_text, output_dir
    from sim.runs.patrol import _json_default
    from sim.world.groundtruth import groundtruth_text

    proj = LocalProjection(sc.origin.lat, sc.origin.lon)
    ins = inspect(
        data,
        [p.time_s for p in timeline.patrols],
        source,
        sc.stack.mapping.occupancy.overlap_threshold,
        sc.timeline,
    )
    match = gt_match(ins, timeline)
    metrics: dict = {
        "occupancy_source": source,
        "patrols": [],
        "alignment": [a.as_dict() if a else None for a in ins.alignments],
    }
    with output_dir(out) as tmp:
        for k, (p, d) in enumerate(zip(timeline.patrols, data)):
            sub = tmp / f"patrol_{k}"
            sub.mkdir()
            atomic_write_text(sub / "groundtruth.geojson", groundtruth_text(p.lot, proj))
            atomic_write_text(sub / "map.geojson", maps[k])
            buf = io.BytesIO()
            ground = d.inspector.ground_cells() if d.inspector is not None else np.zeros((0, 2))
            marks = d.inspector.markings_array() if d.inspector is not None else np.zeros((0, 5))
            np.savez_compressed(buf, object_points=d.lrf_points, ground_cells=ground, markings=marks)
            atomic_write_bytes(sub / "lrf_points.npz", buf.getvalue())
            metrics["patrols"].append(patrol_metrics(k, sub))
        metrics["history"] = history_metrics(ins, timeline, match)
        atomic_write_text(tmp / "occupancy.csv", occupancy_csv(ins, timeline, match))
        atomic_write_text(tmp / "violations.csv", violations_csv(ins, timeline, match))
        atomic_write_text(tmp / "map.geojson", geojson.dumps(map_geojson(ins, data, proj, path)))
        atomic_write_text(tmp / "metrics.json", json.dumps(metrics, indent=2, default=_json_default) + "\n")
        atomic_write_bytes(tmp / "occupancy.png", occupancy_plot(ins, timeline))
        atomic_write_text(tmp / "report.md", report_md(sc, timeline, ins, match, metrics, source))
        atomic_write_text(tmp / "config.resolved.toml", dump_toml(sc))
        files = sorted(p.name for p in tmp.iterdir())
    return ins, metrics, files


@dataclass(frozen=True)
class _Box:
    """A vehicle footprint read back from a map file."""

    polygon: np.ndarray
    confidence: float = 1.0

    def corners(self) -> np.ndarray:
        return self.polygon


def read_patrol(folder: Path, proj: LocalProjection, lrf_only: bool = False) -> tuple[PatrolData, str]:
    """One ``patrol_<k>`` folder of an ``spr patrol`` output back into :class:`PatrolData` (+ its map text);
    ``lrf_only``: markings and spots from the saved guideline map (the LRF's), not the patrol's map."""
    from mapping.spots import Spot
    from perception.types import LineSegment

    text = (folder / "map.geojson").read_text()
    fproj, feats = geojson.read_collection(folder / "map.geojson")
    segs, spots, vehicles = [], [], []
    for f in feats:
        g = proj.to_local(fproj.to_lonlat(f.geometry))
        if f.kind == "marking":
            segs.append(
                LineSegment(
                    tuple(g[0]),
                    tuple(g[-1]),
                    float(f.properties.get("width_m", 0.1)),
                    int(f.properties.get("support", 1)),
                    "map",
                )
            )
        elif f.kind == "spot":
            ent = (
                proj.to_local(np.asarray(f.properties["entrance"], float))
                if "entrance" in f.properties
                else g[:2]
            )
            spots.append(Spot(g, f.properties["type"], ent, float(f.properties.get("confidence", 1.0))))
        elif f.kind == "vehicle":
            vehicles.append(_Box(g))
    z = np.load(folder / "lrf_points.npz")
    ins = LrfInspector.from_points(
        z["object_points"], z["ground_cells"], markings=z["markings"] if "markings" in z.files else None
    )
    if lrf_only and "markings" in z.files:  # the laser inspection mode: the LRF's own markings and spots
        from mapping.spots import detect_spots

        segs = ins.marking_segments()
        spots = detect_spots(segs)
    return PatrolData(tuple(segs), tuple(spots), tuple(vehicles), ins.object_points(), ins), text


def reinspect(folder: str | Path, out: str | Path, source: str) -> tuple[Inspection, dict, list[str]]:
    """Redo the inspection of an ``spr patrol`` output with another occupancy source (no simulation).
    The vehicle footprints are those the runs made (``lrf``/``fused``/``rgbd`` share a fused run's)."""
    from robot.config import load_toml
    from sim.runs.outputs import check_output_dir

    folder = Path(folder)
    if source not in SOURCES:
        raise ConfigError(f"--occupancy-source: {source!r} is not one of {'|'.join(SOURCES)}")
    try:
        old = json.loads((folder / "metrics.json").read_text())
    except (OSError, ValueError) as err:
        raise ConfigError(f"{folder}: not an spr patrol output ({err})") from None
    sc = load_toml(Scenario, folder / "config.resolved.toml")
    timeline = plan(sc)
    out = check_output_dir(out)
    proj = LocalProjection(sc.origin.lat, sc.origin.lon)
    read = [
        read_patrol(folder / f"patrol_{k}", proj, lrf_only=source == "lrf")
        for k in range(len(timeline.patrols))
    ]
    path_feats = [f for f in geojson.read_collection(folder / "map.geojson")[1] if f.kind == "path"]
    path = (
        np.column_stack((np.zeros(len(path_feats[0].geometry)), path_feats[0].geometry))
        if path_feats
        else np.zeros((0, 3))
    )
    return write_outputs(
        sc,
        timeline,
        [r[0] for r in read],
        [r[1] for r in read],
        out,
        source,
        path,
        lambda k, sub: old["patrols"][k],
    )
