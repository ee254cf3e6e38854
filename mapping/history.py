"""The multi-patrol inspection (Wanayuth et al.): per-spot history over repeated patrols of one lot.

No ground truth: what each patrol's run mapped (:class:`PatrolData`, each in its own ``map`` frame)
and when it ran go in, the history comes out (:class:`Inspection`). The same on the robot (patrols
replayed from logs) and in the twin. :func:`inspect`, step by step:

1. align — each patrol's marking map onto the one before by ICP on the markings
   (:func:`mapping.patrols.align_maps`), chained into patrol 0's frame (a failed alignment keeps the
   frame of the patrol before);
2. reference spots — patrol 0's mapped spots plus those first seen later (a later spot that matches a
   reference spot by IoU ≥ 0.5 after alignment is that spot, :func:`mapping.patrols.match_spots`);
3. observe — per reference spot and patrol: occupancy from the configured source (``footprints``:
   the vehicle footprint tracks; ``lrf``: the vertical LRF's object points alone; ``fused``: the laser
   where it saw the spot, else the footprints), the laser points of its vehicle, its footprint;
4. compare — where a spot is occupied in two patrols in a row, the two views of its vehicle, after a
   local refinement of the alignment on the markings around the spot (:func:`mapping.patrols.align_local`),
   by the paper's mean nearest-point distance (same vehicle below ``same_vehicle_m``);
5. classify — ``empty`` / ``occupied`` / ``continuing`` per spot and patrol
   (:func:`mapping.patrols.spot_histories`) and long-term parking (:func:`mapping.patrols.long_term`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from mapping.laser_inspection import LrfInspector, fuse, laser_only
from mapping.occupancy import occupancy, overlap_fractions
from mapping.patrols import (
    Alignment,
    CompareConfig,
    Comparison,
    SpotObservation,
    Violation,
    align_local,
    align_maps,
    long_term,
    match_spots,
    segment_array,
    spot_histories,
    transform_xy,
)
from perception.geometry import Pose2

OccupancyMode = Literal["footprints", "lrf", "fused"]


@dataclass(frozen=True)
class HistoryConfig:
    """How the inspection decides. ``occupancy``: the source of per-patrol occupancy (as the stack's
    ``mapping.occupancy``); ``overlap``: vehicle/spot overlap fraction for occupied by a footprint;
    ``same_vehicle_m`` [m]: mean nearest-point distance below which two views are the same vehicle;
    long-term parking: seen in ``long_term_patrols`` patrols in a row, or parked longer than
    ``long_term_s`` [s] (None: the patrol count only)."""

    occupancy: OccupancyMode = "fused"
    overlap: float = 0.2
    same_vehicle_m: float = CompareConfig.threshold
    long_term_patrols: int = 3
    long_term_s: float | None = None


@dataclass(frozen=True)
class PatrolData:
    """What one patrol's run left for the inspection, all in that patrol's ``map`` frame: the marking
    map's segments (``p0``, ``p1``), the detected spots (:class:`mapping.spots.Spot`), the vehicle
    footprints (``corners()`` (4,2) [m]), the LRF's object points (N,3) [m] and its inspector."""

    segments: tuple
    spots: tuple
    vehicles: tuple
    lrf_points: np.ndarray
    inspector: LrfInspector | None = None


@dataclass
class Inspection:
    """The history: per patrol the alignment to the one before (None for patrol 0) and the pose into
    patrol 0's frame; per reference spot (in patrol 0's frame) its polygon, type, entrance and the
    first patrol that mapped it; ``observations``/``confidence`` [patrol][spot]; ``states`` and
    ``comparisons`` [spot][patrol]; the long-term ``violations``."""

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
    violations: list[Violation] = field(default_factory=list)


def inspect(data: Sequence[PatrolData], times_s: Sequence[float], cfg: HistoryConfig) -> Inspection:
    """The history of the patrols ``data`` made at ``times_s`` [s] (steps of the module docstring)."""
    aligns, to_ref = _align(data)  # 1. align
    polys, types, entrances, first = _reference_spots(data, to_ref)  # 2. reference spots
    obs, conf = _observe(data, to_ref, polys, entrances, cfg)  # 3. observe
    _refine_locally(data, to_ref, polys, obs)  # 4. compare (local refinement) ...
    axes = [_axis(p, e) for p, e in zip(polys, entrances)]
    states, comps = spot_histories(obs, axes, CompareConfig(threshold=cfg.same_vehicle_m))  # ... 5. classify
    viol = long_term(states, times_s, cfg.long_term_patrols, cfg.long_term_s)
    return Inspection(aligns, to_ref, polys, types, entrances, first, obs, conf, states, comps, viol)


def _align(data: Sequence[PatrolData]) -> tuple[list[Alignment | None], list[Pose2]]:
    aligns: list[Alignment | None] = [None]
    to_ref = [Pose2(0.0, 0.0, 0.0)]
    for k in range(1, len(data)):
        al = align_maps(data[k].segments, data[k - 1].segments)
        aligns.append(al)
        to_ref.append(to_ref[k - 1].compose(al.pose if al.ok else Pose2(0.0, 0.0, 0.0)))
    return aligns, to_ref


def _reference_spots(data: Sequence[PatrolData], to_ref: Sequence[Pose2]):
    polys, types, entrances, first = [], [], [], []
    for k, d in enumerate(data):
        matched = {j for _, j, _ in match_spots(polys, [s.polygon for s in d.spots], pose=to_ref[k])}
        for j, s in enumerate(d.spots):
            if j not in matched:
                polys.append(transform_xy(to_ref[k], s.polygon))
                types.append(s.type)
                entrances.append(transform_xy(to_ref[k], s.entrance))
                first.append(k)
    return polys, types, entrances, first


def _observe(data, to_ref, polys, entrances, cfg: HistoryConfig):
    """Per patrol and reference spot: occupancy, confidence, the vehicle's points and footprint (in
    patrol 0's frame)."""
    obs, conf = [], []
    for k, d in enumerate(data):
        back = to_ref[k].inverse()
        local = [transform_xy(back, p) for p in polys]
        local_ent = [transform_xy(back, e) for e in entrances]
        occ = occupancy(local, list(d.vehicles), cfg.overlap) if local else []
        if cfg.occupancy in ("lrf", "fused"):
            laser = (
                d.inspector.occupancy(local, local_ent)
                if d.inspector is not None
                else [(None, 0.0)] * len(local)
            )
            occ = laser_only(laser) if cfg.occupancy == "lrf" else fuse(occ, laser)
        owners = overlap_fractions(local, list(d.vehicles)) if local else []
        row, crow = [], []
        for poly, ent, (o, c), (f, vi) in zip(local, local_ent, occ, owners):
            pts = (
                d.inspector.points_in(poly, d.lrf_points, ent)
                if d.inspector is not None
                else np.zeros((0, 3))
            )
            fp = transform_xy(to_ref[k], d.vehicles[vi].corners()) if vi >= 0 and f > cfg.overlap else None
            row.append(SpotObservation(bool(o), transform_xy(to_ref[k], pts), fp))
            crow.append(float(c))
        obs.append(row)
        conf.append(crow)
    return obs, conf


def _refine_locally(data, to_ref, polys, obs) -> None:
    """Each comparison (k-1, k) after a local refinement on the markings around the spot: the points of
    patrol k once more, moved by it (``SpotObservation.points_vs_before``)."""
    segs = [
        np.array([transform_xy(to_ref[k], s) for s in segment_array(d.segments)]).reshape(-1, 2, 2)
        for k, d in enumerate(data)
    ]
    for k in range(1, len(data)):
        for si, poly in enumerate(polys):
            o, before = obs[k][si], obs[k - 1][si]
            if not (o.occupied and before.occupied) or len(o.points) == 0:
                continue
            loc = align_local(segs[k], segs[k - 1], np.mean(poly, axis=0))
            if loc.ok:
                obs[k][si] = SpotObservation(
                    o.occupied, o.points, o.footprint, transform_xy(loc.pose, o.points)
                )


def _axis(polygon: np.ndarray, entrance: np.ndarray) -> np.ndarray:
    """Unit vector from the entrance into the stall."""
    a = np.asarray(polygon).mean(axis=0) - np.asarray(entrance).mean(axis=0)
    n = float(np.linalg.norm(a))
    return a / n if n > 1e-9 else np.array([1.0, 0.0])


def summary(ins: Inspection) -> dict:
    """The history in numbers, without ground truth: spots, per patrol how many spots are in each
    state, the comparisons by verdict (the mean nearest-point distances [m] of those the laser points
    decided), the long-term stays."""
    n_p = len(ins.alignments)
    per_patrol = [
        {st: sum(row[k] == st for row in ins.states) for st in ("empty", "occupied", "continuing")}
        for k in range(n_p)
    ]
    verdicts = ("same", "different", "unknown")
    counts = dict.fromkeys(verdicts, 0)
    by_footprint = dict.fromkeys(verdicts, 0)
    dist: dict[str, list[float]] = {v: [] for v in verdicts}
    for row in ins.comparisons:
        for c in row:
            if c is None:
                continue
            counts[c.verdict] += 1
            if c.reason.startswith("footprints"):
                by_footprint[c.verdict] += 1  # the points were too few: decided on the footprints
            elif c.verdict != "unknown":
                dist[c.verdict].append(c.mean_distance)
    comparisons = {
        v: {
            "n": counts[v],
            "by_footprint": by_footprint[v],
            "mean_distance_m": float(np.mean(dist[v])) if dist[v] else None,
            "max_distance_m": float(np.max(dist[v])) if dist[v] else None,
        }
        for v in verdicts
    }
    return {
        "spots": len(ins.ref_polygons),
        "first_seen": list(ins.first_seen),
        "per_patrol": per_patrol,
        "comparisons": comparisons,
        "long_term": [
            {
                "spot": f"s{v.spot}",
                "since_patrol": v.since_patrol,
                "flagged_patrol": v.flagged_patrol,
                "patrols": v.patrols,
                "duration_s": v.duration_s,
            }
            for v in ins.violations
        ],
    }
