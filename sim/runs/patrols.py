"""``spr patrol``: the patrols of a timeline, each a closed-loop run building its own map; then the
multi-patrol inspection of Wanayuth et al. (:mod:`mapping.history`), scored against the timeline.

1. :func:`plan` — the scenario's lot and :class:`sim.world.timeline.Timeline` (validated before anything
   runs).
2. :func:`simulate_patrol` — one patrol: the lot with that patrol's vehicles and sun in MuJoCo, the
   :class:`robot.stack.Stack` on its estimated pose, and the LRF inspector beside it
   (:class:`sim.runs.history.LrfBeside`); with ``record`` every frame the stack got goes to a log
   (:mod:`sim.runs.record`) that ``spr robot patrol`` replays into the same history.
3. :func:`mapping.history.inspect` — alignment, reference spots, per-spot occupancy from the chosen
   source (``camera``/``rgbd``: vehicle footprint tracks; ``lrf``: the laser inspection mode, laser
   alone: markings and spots from the LRF's paint returns, occupancy from its object points;
   ``fused``: the laser where it saw the spot, else the footprints), same-vehicle comparison, states,
   long-term parking.
4. :func:`run_patrols` — everything into ``out``: the history files of :mod:`sim.runs.history`
   (``occupancy.csv``, ``violations.csv``, ``map.geojson`` with ``history``, ``occupancy.png``,
   ``report.md``), ``metrics.json`` (state accuracy vs the GT timeline, long-term precision/recall,
   same-vehicle distances, alignments, the history in numbers, per-patrol map scores),
   ``config.resolved.toml`` and per patrol ``patrol_<k>/map.geojson``, ``groundtruth.geojson`` and
   ``lrf_points.npz``.
"""

from __future__ import annotations

import dataclasses
import json
import traceback
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mapping import geojson
from mapping.geo import LocalProjection
from mapping.history import HistoryConfig, Inspection, PatrolData, inspect, summary
from mapping.laser_inspection import LrfInspector
from robot.config import ConfigError
from robot.stack import OCCUPANCY_SOURCES
from sim.runs.history import GroundTruth, LrfBeside, Schedule, long_term_rule, patrol_data, report_md
from sim.scenario import Scenario, with_occupancy_source
from sim.world.timeline import PatrolPlan, Timeline, build_timeline, format_clock

SOURCES = tuple(OCCUPANCY_SOURCES)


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


def simulate_patrol(
    sc: Scenario, p: PatrolPlan, seed_offset: int = 0, progress=None, frame_hook=None
) -> PatrolRecord:
    """One closed-loop patrol of ``p.lot`` (:func:`sim.runs.patrol.simulate` on a given lot) with the
    LRF inspector beside the stack; ``frame_hook(frame)`` sees every frame the stack gets."""
    from sim.runs.patrol import simulate

    lrf = LrfBeside()
    result = simulate(
        sc,
        progress=progress,
        frame_hook=frame_hook,
        lot=p.lot,
        seed_offset=seed_offset,
        after_step=lrf.after_step,
    )
    if lrf.seconds:
        result.timing["lrf_inspection"] = lrf.seconds
    return PatrolRecord(p, result, lrf.inspector(result.stack))


# ------------------------------------------------------------------------------------------ 3. inspection
def history_config(sc: Scenario, source: str) -> HistoryConfig:
    """The inspection settings of ``sc`` for occupancy source ``source`` (``camera``/``rgbd`` are both
    the footprint tracks; the vehicle footprints come from the run)."""
    t = sc.timeline
    return HistoryConfig(
        occupancy=OCCUPANCY_SOURCES[source][1],
        overlap=sc.stack.mapping.occupancy.overlap_threshold,
        same_vehicle_m=t.same_vehicle_m,
        long_term_patrols=t.long_term_patrols,
        long_term_s=t.long_term_s,
    )


def schedule_of(timeline: Timeline) -> Schedule:
    times = tuple(p.time_s for p in timeline.patrols)
    return Schedule(times, tuple(format_clock(t) for t in times))


# ------------------------------------------------------------------------------------------ 4. outputs
@dataclass(frozen=True)
class PatrolFailure:
    """A patrol that raised: which one, the error in one line, the whole traceback."""

    index: int
    time: str
    error: str
    traceback: str

    def as_dict(self) -> dict:
        return {
            "patrol": self.index,
            "time": self.time,
            "error": self.error,
            "traceback": f"patrol_{self.index}/traceback.txt",
        }


def _failure(p: PatrolPlan, err: Exception) -> PatrolFailure:
    from sim.runs.outputs import error_line

    return PatrolFailure(
        p.index,
        format_clock(p.time_s),
        error_line(err),
        "".join(traceback.format_exception(type(err), err, err.__traceback__)),
    )


@dataclass
class PatrolRun:
    timeline: Timeline
    inspection: Inspection
    metrics: dict
    files: list[str]
    records: list[PatrolRecord]
    failed: list[PatrolFailure] = dataclasses.field(default_factory=list)


def run_patrols(
    sc: Scenario,
    out: str | Path,
    source: str = "fused",
    progress=None,
    record: str | Path | None = None,
    force: bool = False,
) -> PatrolRun:
    """Plan, run every patrol, inspect, write the outputs (atomically replacing ``out``). ``record``: a
    folder that receives each patrol's frames as the log ``patrol_<k>`` (MCAP) with its sidecars
    (:func:`sim.runs.record.write_sidecars`).

    A patrol that raises (a defect, not bad input) is left out and the others go on: the inspection is
    that of the patrols that finished, and the failure (which patrol, the error in one line, its
    traceback in ``patrol_<k>/traceback.txt``) is in ``metrics.json`` (``failed_patrols``), the report
    and the returned :class:`PatrolRun`. :class:`sim.runs.outputs.RunFailed` when every patrol failed."""
    from robot.stack import map_collection
    from sim.runs.outputs import RunFailed, check_output_dir
    from sim.runs.patrol import score
    from sim.runs.record import recording, write_sidecars

    out = check_output_dir(out, "patrol", force)
    timeline = plan(sc)  # every ConfigError before anything runs
    if source not in SOURCES:
        raise ConfigError(f"--occupancy-source: {source!r} is not one of {'|'.join(SOURCES)}")
    if record is not None:
        record = check_output_dir(record)
    proj = LocalProjection(sc.origin.lat, sc.origin.lon)
    n = len(timeline.patrols)
    records, failed = [], []
    for p in timeline.patrols:
        psc = patrol_scenario(sc, p, source)
        cb = None if progress is None else (lambda f, t, k=p.index: progress((k + f) / n, k, t))
        try:
            if record is None:
                records.append(simulate_patrol(psc, p, p.index, cb))
                continue
            log = Path(record) / f"patrol_{p.index}"
            with recording(psc, log, time_of_day_s=p.time_s) as hook:
                records.append(simulate_patrol(psc, p, p.index, cb, frame_hook=hook))
            write_sidecars(psc, records[-1].result, log, _replay_note(sc, timeline, p.index))
        except ConfigError:
            raise
        except Exception as err:  # one patrol's defect: the others go on
            failed.append(_failure(p, err))
    if not records:
        raise RunFailed(f"every patrol failed (patrol 0: {failed[0].error}); nothing written to {out}")
    ran = [r.plan.index for r in records]
    timeline = dataclasses.replace(
        timeline,
        patrols=tuple(timeline.patrols[k] for k in ran),
        occupants=tuple(timeline.occupants[k] for k in ran),
    )
    data = [patrol_data(r.result.snapshot, r.inspector) for r in records]
    maps = [geojson.dumps(map_collection(r.result.snapshot, proj)) for r in records]

    def per_patrol(r: PatrolRecord, sub: Path) -> dict:
        m = score(sub / "map.geojson", sub / "groundtruth.geojson", r.result)
        return {
            "patrol": r.plan.index,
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
        sc,
        timeline,
        data,
        maps,
        out,
        source,
        paths,
        lambda k, sub: per_patrol(records[k], sub),
        force,
        failed,
    )
    return PatrolRun(timeline, ins, metrics, files, records, failed)


def _replay_note(sc: Scenario, timeline: Timeline, k: int) -> str:
    """The sidecar's comment: which patrol this is and how to replay them all."""
    n = len(timeline.patrols)
    logs = " ".join(f"--log patrol_{i}" for i in range(n))
    times = " ".join(f"--time {format_clock(p.time_s)}" for p in timeline.patrols)
    return (
        f"patrol {k} of {n} of the timeline of {sc.name!r}, at {format_clock(timeline.patrols[k].time_s)};\n"
        f"the history of all of them: spr robot patrol --config THIS {logs} {times} --out DIR"
    )


def write_outputs(
    sc: Scenario,
    timeline: Timeline,
    data: list[PatrolData],
    maps: list[str],
    out: Path,
    source: str,
    path: np.ndarray,
    patrol_metrics,
    force: bool = False,
    failed: tuple[PatrolFailure, ...] | list[PatrolFailure] = (),
) -> tuple[Inspection, dict, list[str]]:
    """Inspect ``data`` and write every output into ``out``; ``patrol_metrics(k, folder)`` scores the
    k-th patrol of ``timeline``; ``failed``: the patrols that raised (left out of ``timeline``)."""
    from robot.config import dump_toml
    from sim.eval.history import gt_match, history_metrics
    from sim.runs.history import write_history, write_patrol
    from sim.runs.outputs import atomic_write_text, output_dir
    from sim.runs.patrol import _json_default
    from sim.world.groundtruth import groundtruth_text

    proj = LocalProjection(sc.origin.lat, sc.origin.lon)
    schedule = schedule_of(timeline)
    cfg = history_config(sc, source)
    ins = inspect(data, schedule.times_s, cfg)
    match = gt_match(ins, timeline)
    metrics: dict = {
        "occupancy_source": source,
        "patrols": [],
        "alignment": [a.as_dict() if a else None for a in ins.alignments],
    }
    if failed:
        metrics["failed_patrols"] = [f.as_dict() for f in failed]
    with output_dir(out, "patrol", force) as tmp:
        for f in failed:
            atomic_write_text(tmp / f"patrol_{f.index}" / "traceback.txt", f.traceback)
        for k, (p, d) in enumerate(zip(timeline.patrols, data)):
            sub = tmp / f"patrol_{p.index}"
            write_patrol(sub, maps[k], d)
            atomic_write_text(sub / "groundtruth.geojson", groundtruth_text(p.lot, proj))
            metrics["patrols"].append(patrol_metrics(k, sub))
        metrics["history"] = history_metrics(ins, timeline, match)
        metrics["inspection"] = summary(ins)
        gt = GroundTruth(match, timeline.states(), metrics["history"])
        report = report_md(
            f"spr patrol — {sc.name}",
            _intro(ins, metrics, source, cfg) + _failed_lines(failed),
            _patrol_rows(timeline, metrics),
            ins,
            schedule,
            metrics["inspection"],
            gt,
        )
        write_history(tmp, ins, data, schedule, proj, path, report, gt)
        atomic_write_text(tmp / "metrics.json", json.dumps(metrics, indent=2, default=_json_default) + "\n")
        atomic_write_text(tmp / "config.resolved.toml", dump_toml(sc))
        files = sorted(p.name for p in tmp.iterdir())
    return ins, metrics, files


def _intro(ins: Inspection, metrics: dict, source: str, cfg: HistoryConfig) -> list[str]:
    st, lt = metrics["history"]["states"], metrics["history"]["long_term"]
    return [
        f"{len(metrics['patrols'])} patrols, occupancy source `{source}`, {len(ins.ref_polygons)} mapped "
        f"spots ({st['matched_spots']} matched to {st['gt_spots']} ground-truth spots).",
        "",
        f"- per-spot per-patrol state accuracy: **{st['accuracy']:.3f}** over {st['n']} (spot, patrol) cells",
        f"- long-term parking ({long_term_rule(cfg)}): precision {lt['precision']:.2f}, recall "
        f"{lt['recall']:.2f} (TP {lt['tp']}, FP {lt['fp']}, FN {lt['fn']})",
    ]


def _failed_lines(failed: list[PatrolFailure]) -> list[str]:
    if not failed:
        return []
    lines = ["", f"**{len(failed)} patrol(s) failed** and are left out of the history:", ""]
    return lines + [
        f"- patrol {f.index} ({f.time}): `{f.error}` ([traceback](patrol_{f.index}/traceback.txt))"
        for f in failed
    ]


def _patrol_rows(timeline: Timeline, metrics: dict) -> tuple[list[str], list[list[str]]]:
    head = ["patrol", "time", "sun az/el [deg]", "sim / wall [s]"]
    rows = []
    for k, p in enumerate(timeline.patrols):
        r = metrics["patrols"][k]
        rows.append(
            [
                str(p.index),
                format_clock(p.time_s),
                f"{p.sun_azimuth_deg:.0f} / {p.sun_elevation_deg:.0f}",
                f"{r['sim_time_s']:.0f} / {r['wall_time_s']:.0f}",
            ]
        )
    return head, rows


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


def reinspect(
    folder: str | Path, out: str | Path, source: str, force: bool = False
) -> tuple[Inspection, dict, list[str]]:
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
    out = check_output_dir(out, "patrol", force)
    proj = LocalProjection(sc.origin.lat, sc.origin.lon)
    ran = [m.get("patrol", k) for k, m in enumerate(old["patrols"])]  # the patrols that finished
    failed = [
        PatrolFailure(f["patrol"], f["time"], f["error"], (folder / f["traceback"]).read_text())
        for f in old.get("failed_patrols", [])
    ]
    timeline = dataclasses.replace(
        timeline,
        patrols=tuple(timeline.patrols[k] for k in ran),
        occupants=tuple(timeline.occupants[k] for k in ran),
    )
    read = [read_patrol(folder / f"patrol_{k}", proj, lrf_only=source == "lrf") for k in ran]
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
        force,
        failed,
    )
