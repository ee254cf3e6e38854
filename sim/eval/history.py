"""The patrol history scored against the twin's ground-truth timeline.

* :func:`gt_match` — the inspection's reference spots one to one onto the lot's spots (IoU ≥ 0.5,
  highest first);
* :func:`history_metrics` — on the matched spots, the per-spot per-patrol state accuracy (with the
  confusion of true against predicted states), long-term parking precision and recall on
  (spot, flagged patrol) pairs, and the same-vehicle distances split by what the pair truly was.
"""

from __future__ import annotations

import numpy as np

from mapping.history import Inspection
from mapping.patrols import long_term, match_spots, state_accuracy
from sim.world.timeline import Timeline


def gt_match(ins: Inspection, timeline: Timeline) -> dict[int, str]:
    """Reference spot index → GT spot id (IoU ≥ 0.5, one to one)."""
    gt = timeline.patrols[0].lot.spots
    pairs = match_spots([s.polygon for s in gt], ins.ref_polygons, min_iou=0.5)
    return {j: gt[i].id for i, j, _ in pairs}


def history_metrics(ins: Inspection, timeline: Timeline, match: dict[int, str]) -> dict:
    """State accuracy on matched spots, long-term precision/recall, same-vehicle distances [m]."""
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
