"""Human-readable outputs of a run: ``map.png`` (map layers over the ground truth) and ``report.md``."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from sim.eval.metrics import SPOT_TYPES

# map.png's colours: the ground truth in greys, under the map's layers
_GT_MARKING, _GT_SPOT, _GT_VEHICLE, _GT_STRUCTURE = "#8c8c8c", "#8c8c8c", "#6e6e6e", "#4d4338"
_MAPPED_MARKING, _MAPPED_VEHICLE = "white", "#5bc0de"
_SPOT_EMPTY, _SPOT_OCCUPIED = "#5cb85c", "#d9534f"
_TRUE_PATH, _EST_PATH = "#7CFC00", "#ff9900"
MARGIN_M = 2.0  # [m] around everything drawn


def map_extent(lot, snap, truth: np.ndarray) -> tuple[float, float, float, float]:
    """(xmin, ymin, xmax, ymax) [m] of everything map.png draws: the lot with its structure, what the
    stack mapped (markings, spots, vehicles) and both paths."""
    pts = [np.asarray(lot.extent(), float).reshape(2, 2)]
    pts += [np.array([s.p0, s.p1], float) for s in snap.segments]
    pts += [np.asarray(sp.polygon, float) for sp in snap.spots]
    pts += [np.asarray(v.corners(), float) for v in snap.vehicles]
    if len(truth):
        pts.append(np.asarray(truth, float)[:, 1:3])
    if len(snap.path):
        pts.append(np.asarray(snap.path, float)[:, 1:3])
    a = np.vstack([p.reshape(-1, 2) for p in pts])
    a = a[np.all(np.isfinite(a), axis=1)]
    return float(a[:, 0].min()), float(a[:, 1].min()), float(a[:, 0].max()), float(a[:, 1].max())


def map_png(lot, snap, truth: np.ndarray, title: str = "", dpi: int = 110, max_px: int = 2600) -> bytes:
    """Top-down picture of the whole map: the ground truth in greys (markings, spot outlines, vehicles
    filled, structure), over it the mapped markings (white), detected spots (green: empty, red:
    occupied), mapped vehicles (blue outlines), the true path (a wide green band) and the estimated path
    (a thin orange line on it), with a legend under the map."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    from matplotlib.patches import Polygon as MplPolygon

    x0, y0, x1, y1 = map_extent(lot, snap, truth)
    x0, y0, x1, y1 = x0 - MARGIN_M, y0 - MARGIN_M, x1 + MARGIN_M, y1 + MARGIN_M
    w, h = x1 - x0, y1 - y0
    scale = min(max_px / dpi / w, (max_px / dpi - 2.0) / h, 0.35)  # [in/m]; 2 in for title and legend
    fig_w = max(6.0, w * scale)
    fig, ax = plt.subplots(figsize=(fig_w, max(3.0, h * scale) + 2.0), dpi=dpi)
    ax.set_facecolor("#2b2b2b")
    for st in lot.statics:
        ax.add_patch(MplPolygon(st.footprint, closed=True, fc=_GT_STRUCTURE, ec="#7a6a58", lw=0.8, zorder=1))
    for s in lot.spots:
        ax.add_patch(MplPolygon(s.polygon, closed=True, fill=False, ec=_GT_SPOT, lw=0.7, ls="--", zorder=1))
    for m in lot.markings:
        ax.plot(
            [m.p0[0], m.p1[0]], [m.p0[1], m.p1[1]], color=_GT_MARKING, lw=3.0, solid_capstyle="butt", zorder=1
        )
    for v in lot.vehicles:
        ax.add_patch(MplPolygon(v.footprint(), closed=True, fc=_GT_VEHICLE, ec="#b0b0b0", lw=0.8, zorder=1))
    for sp, occ in zip(snap.spots, snap.occupied):
        c = _SPOT_OCCUPIED if occ else _SPOT_EMPTY
        ax.add_patch(MplPolygon(sp.polygon, closed=True, fc=c, alpha=0.4, ec=c, lw=1.2, zorder=2))
    for s in snap.segments:
        ax.plot([s.p0[0], s.p1[0]], [s.p0[1], s.p1[1]], color=_MAPPED_MARKING, lw=1.3, zorder=3)
    for v in snap.vehicles:
        ax.add_patch(MplPolygon(v.corners(), closed=True, fill=False, ec=_MAPPED_VEHICLE, lw=1.4, zorder=3))
    if len(truth):
        ax.plot(
            truth[:, 1], truth[:, 2], color=_TRUE_PATH, lw=4.0, alpha=0.55, solid_capstyle="round", zorder=4
        )
    if len(snap.path):
        ax.plot(snap.path[:, 1], snap.path[:, 2], color=_EST_PATH, lw=1.0, zorder=5)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("x east [m]", fontsize=11)
    ax.set_ylabel("y north [m]", fontsize=11)
    ax.tick_params(labelsize=10)
    ax.set_title(title or "the map over the ground truth", fontsize=14)
    legend = [
        Line2D([], [], color=_MAPPED_MARKING, lw=1.3, label="mapped marking"),
        Patch(fc=_SPOT_EMPTY, alpha=0.6, ec=_SPOT_EMPTY, label="detected spot, empty"),
        Patch(fc=_SPOT_OCCUPIED, alpha=0.6, ec=_SPOT_OCCUPIED, label="detected spot, occupied"),
        Patch(fill=False, ec=_MAPPED_VEHICLE, lw=1.4, label="mapped vehicle"),
        Line2D([], [], color=_GT_MARKING, lw=3.0, label="true marking"),
        Patch(fill=False, ec=_GT_SPOT, ls="--", label="true spot"),
        Patch(fc=_GT_VEHICLE, ec="#b0b0b0", label="true vehicle"),
        Patch(fc=_GT_STRUCTURE, ec="#7a6a58", label="structure"),
        Line2D([], [], color=_TRUE_PATH, lw=4.0, alpha=0.55, label="true path"),
        Line2D([], [], color=_EST_PATH, lw=1.0, label="estimated path"),
    ]
    ncol = max(2, min(5, int(fig_w / 2.4)))
    rows = -(-len(legend) // ncol)
    fig.legend(
        handles=legend,
        loc="lower center",
        ncol=ncol,
        fontsize=10,
        facecolor="#2b2b2b",
        edgecolor="#2b2b2b",
        labelcolor="white",
        framealpha=1.0,
    )
    fig.tight_layout(rect=(0, (0.28 * rows + 0.2) / fig.get_figheight(), 1, 1))
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


def fmt(x, nd: int = 3) -> str:
    """A table cell: floats to ``nd`` decimals, None as a dash, anything else as ``str``."""
    if x is None:
        return "–"
    if isinstance(x, float):
        return f"{x:.{nd}f}"
    return str(x)


def spot_table(metrics: dict) -> str:
    rows = [
        "| type | TP | FN | FP | precision | recall | F1 |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    sp = metrics.get("spots", {})
    for name in (*SPOT_TYPES, "overall"):
        m = sp.get("overall") if name == "overall" else sp.get("per_type", {}).get(name)
        if not m or (name != "overall" and m.get("tp", 0) + m.get("fn", 0) + m.get("fp", 0) == 0):
            continue
        rows.append(
            f"| {name} | {m['tp']} | {m['fn']} | {m['fp']} | "
            f"{fmt(m['precision'])} | {fmt(m['recall'])} | {fmt(m['f1'])} |"
        )
    return "\n".join(rows)


def occupancy_table(metrics: dict) -> str:
    rows = [
        "| type | TP | TN | FP | FN | precision | recall | accuracy |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    oc = metrics.get("occupancy", {})
    for name in (*SPOT_TYPES, "overall"):
        m = oc.get("overall") if name == "overall" else oc.get("per_type", {}).get(name)
        if not m or m.get("tp", 0) + m.get("tn", 0) + m.get("fp", 0) + m.get("fn", 0) == 0:
            continue
        rows.append(
            f"| {name} | {m['tp']} | {m['tn']} | {m['fp']} | {m['fn']} | {fmt(m['precision'])} | "
            f"{fmt(m['recall'])} | {fmt(m['accuracy'])} |"
        )
    return "\n".join(rows)


def vehicle_table(metrics: dict) -> str:
    """The vehicle map: TP/FN/FP, precision, recall, F1, and the matched boxes' centre and heading errors."""
    v = metrics.get("vehicles")
    if not v:
        return "no vehicle scores"
    deg = [
        None if v.get(k) is None else float(np.degrees(v[k]))
        for k in ("heading_error_median_rad", "heading_error_p95_rad")
    ]
    head = (
        "| TP | FN | FP | precision | recall | F1 | centre error median / p95 [m] "
        "| heading error median / p95 [deg] |"
    )
    row = (
        f"| {v['tp']} | {v['fn']} | {v['fp']} | {fmt(v['precision'])} | {fmt(v['recall'])} | "
        f"{fmt(v['f1'])} | {fmt(v.get('centre_error_median_m'), 2)} / "
        f"{fmt(v.get('centre_error_p95_m'), 2)} | {fmt(deg[0], 1)} / {fmt(deg[1], 1)} |"
    )
    return "\n".join([head, "|" + " --- |" * 8, row])


def _lot_line(scenario, lot) -> str:
    """The lot's line of the report: its layout (imported from a file, or as generated: the drawn rows'
    types for a random lot), spots and vehicles."""
    p = getattr(lot, "params", scenario.lot)
    if scenario.layout_file:
        layout = f"imported from `{Path(scenario.layout_file).name}`"
    else:
        types = p.layout
        if p.layout == "mixed" and p.row_types:
            types = "mixed (" + ", ".join(p.row_types) + ")"
        drawn = "drawn at random: " if scenario.lot.layout == "random" else ""
        layout = f"{drawn}`{types}`"
    return f"Lot: layout {layout}, {len(lot.spots)} spots, {len(lot.vehicles)} vehicles"


def _dead_reckoning_line(metrics: dict) -> list[str]:
    loc = metrics.get("localisation", {})
    dr = loc.get("dead_reckoning")
    if not dr:
        return []
    return [
        f"Dead reckoning alone (the EKF on odometry and IMU): ATE RMSE {mm(dr.get('ate_rmse_m'))} mm, "
        "final drift "
        f"{mm(dr.get('final_drift_m'))} mm; SLAM is {fmt(loc.get('ate_improvement'), 1)}× better."
    ]


def mm(x) -> str:
    """A length [m] as millimetres with one decimal (a dash for None)."""
    return fmt(None if x is None else 1000.0 * x, 1)


def time_table(run: dict) -> list[str]:
    """``## Where the time went``: each component's wall time [s] and share of the run's wall time, the
    rest of the loop as ``other``, so that the rows add up to the total; the perception stages below."""
    timing = run.get("timing_s", {})
    wall = run.get("wall_time_s") or 0.0
    top = {k: v for k, v in timing.items() if "." not in k}
    other = max(0.0, wall - sum(top.values()))
    total = max(wall, sum(top.values())) or 1.0
    lines = ["| component | wall [s] | share |", "| --- | ---: | ---: |"]
    for k, v in sorted(top.items(), key=lambda kv: -kv[1]):
        lines.append(f"| {k} | {v:.2f} | {100 * v / total:.0f} % |")
    lines.append(f"| other (the loop, ground truth, hand-over) | {other:.2f} | {100 * other / total:.0f} % |")
    lines.append(f"| **total** | **{total:.2f}** | 100 % |")
    sub = sorted(
        ((k.split(".", 1)[1], v) for k, v in timing.items() if k.startswith("perception.")),
        key=lambda kv: -kv[1],
    )
    if sub:
        lines += ["", "Of perception: " + ", ".join(f"{k} {v:.2f} s" for k, v in sub) + "."]
    return lines


def report_markdown(scenario, metrics: dict, result) -> str:
    mk = metrics.get("markings", {})
    loc = metrics.get("localisation", {}).get("stack", {})
    ctl = metrics.get("control", {})
    run = metrics.get("run", {})
    lines = [
        f"# spr run: {scenario.name} (seed {scenario.seed})",
        "",
        f"{_lot_line(scenario, result.lot)}; "
        f"appearance `{scenario.appearance.preset}`; segmenter `{scenario.stack.perception.segmenter}`; "
        f"SLAM {'on' if scenario.stack.localisation.slam else 'off'}.",
        f"Simulated {fmt(run.get('sim_time_s'), 1)} s in {fmt(run.get('wall_time_s'), 1)} s wall "
        f"(real-time factor {fmt(run.get('real_time_factor'), 2)}); "
        f"patrol completed: {run.get('patrol_completed')}.",
        "",
        "![map](map.png)",
        "",
        "## Spots (IoU ≥ 0.5, one-to-one)",
        "",
        spot_table(metrics),
        "",
        "## Occupancy (on matched spots; occupied = positive)",
        "",
        occupancy_table(metrics),
        "",
        "## Markings",
        "",
        f"Recall {fmt(mk.get('recall'))}, precision {fmt(mk.get('precision'))}, endpoint error median "
        f"{fmt(mk.get('endpoint_error_median_m'))} m, p95 {fmt(mk.get('endpoint_error_p95_m'))} m; "
        f"colour right on {fmt(mk.get('colour_accuracy'))} of the mapped paint.",
        "",
        "## Vehicle map (footprint IoU ≥ 0.3, one-to-one; structure mapped as a vehicle is a false positive)",
        "",
        vehicle_table(metrics),
        "",
        "## Localisation and control",
        "",
        f"ATE RMSE {mm(loc.get('ate_rmse_m'))} mm, heading RMSE {fmt(loc.get('heading_rmse_rad'), 4)} rad, "
        f"final drift {mm(loc.get('final_drift_m'))} mm; "
        f"cross-track RMSE (true path vs route) {mm(ctl.get('cross_track_rmse_m'))} mm.",
        *_dead_reckoning_line(metrics),
        "",
        "The trajectories are beside this report in the TUM format: `trajectory_true.tum` (ground truth) and "
        "`trajectory_est.tum` (the stack's estimate at the same times"
        + (
            "; `trajectory_ekf.tum`: dead reckoning"
            if metrics.get("localisation", {}).get("dead_reckoning")
            else ""
        )
        + "); `evo_ape tum trajectory_true.tum trajectory_est.tum` gives the ATE above.",
        "",
        "## Where the time went",
        "",
        *time_table(run),
    ]
    faults = run.get("faults", [])
    lines += ["", "## Faults", "", *_fault_outcome(metrics.get("faults", {}), run)]
    lines += [f"- {t:.2f} s, {src}: {cause}" for t, src, cause in faults] or ["none"]
    return "\n".join(lines) + "\n"


def _fault_outcome(f: dict, run: dict) -> list[str]:
    """One paragraph on the injected faults (none: nothing), then the log (injections as ``inject``)."""
    if not f.get("injected"):
        return []
    text = f"{f['injected']} fault(s) injected, the first at {fmt(f.get('onset_s'), 2)} s. "
    if f.get("reaction", "none") == "none":
        text += "Nothing reacted to it."
    else:
        text += f"First reaction: {f['reaction']} after {fmt(f.get('reaction_s'), 3)} s ({f.get('reason')})."
    if f.get("stop_s") is not None:
        text += f" Standing still {fmt(f['stop_s'], 2)} s after the fault."
    if f.get("degraded_s"):
        text += f" Degraded mode for {fmt(f['degraded_s'], 1)} s."
    text += (
        f" The run ended by {run.get('stopped_by', '?')}; patrol completed: {run.get('patrol_completed')}."
    )
    return [text, ""]
