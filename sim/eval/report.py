"""Human-readable outputs of a run: ``map.png`` (map layers over the ground truth) and ``report.md``."""

from __future__ import annotations

import io

import numpy as np

from sim.eval.metrics import SPOT_TYPES


def map_png(lot, snap, truth: np.ndarray, dpi: int = 110, max_px: int = 2600) -> bytes:
    """Top-down picture: GT in grey, mapped markings white on dark, detected spots green (empty) or red
    (occupied), fused vehicles blue, true path green, estimated path orange."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon as MplPolygon

    x0, y0, x1, y1 = lot.extent()
    w, h = x1 - x0 + 4, y1 - y0 + 4
    scale = min(max_px / dpi / w, max_px / dpi / h, 0.35)
    fig, ax = plt.subplots(figsize=(max(4.0, w * scale), max(3.0, h * scale) + 0.6), dpi=dpi)
    ax.set_facecolor("#2b2b2b")
    for s in lot.spots:
        ax.add_patch(MplPolygon(s.polygon, closed=True, fill=False, ec="#777777", lw=0.6, ls="--"))
    for m in lot.markings:
        ax.plot(
            [m.p0[0], m.p1[0]], [m.p0[1], m.p1[1]], color="#8a8a8a", lw=2.5, solid_capstyle="butt", zorder=1
        )
    for v in lot.vehicles:
        ax.add_patch(
            MplPolygon(v.footprint(), closed=True, fill=True, fc="#555555", ec="none", alpha=0.6, zorder=1)
        )
    for sp, occ in zip(snap.spots, snap.occupied):
        ax.add_patch(
            MplPolygon(
                sp.polygon,
                closed=True,
                fill=True,
                fc=("#d9534f" if occ else "#5cb85c"),
                alpha=0.45,
                ec=("#d9534f" if occ else "#5cb85c"),
                lw=1.0,
                zorder=2,
            )
        )
    for s in snap.segments:
        ax.plot([s.p0[0], s.p1[0]], [s.p0[1], s.p1[1]], color="white", lw=1.2, zorder=3)
    for v in snap.vehicles:
        ax.add_patch(MplPolygon(v.corners(), closed=True, fill=False, ec="#5bc0de", lw=1.0, zorder=3))
    if len(truth):
        ax.plot(truth[:, 1], truth[:, 2], color="#7CFC00", lw=0.9, label="true path", zorder=4)
    if len(snap.path):
        ax.plot(
            snap.path[:, 1],
            snap.path[:, 2],
            color="#ff9900",
            lw=0.9,
            ls="--",
            label="estimated path",
            zorder=4,
        )
    ax.set_xlim(x0 - 2, x1 + 2)
    ax.set_ylim(y0 - 2, y1 + 2)
    ax.set_aspect("equal")
    ax.set_xlabel("x east [m]")
    ax.set_ylabel("y north [m]")
    ax.set_title("map (white: mapped lines; green/red: empty/occupied spots; grey: ground truth)", fontsize=8)
    ax.legend(loc="upper right", fontsize=7)
    buf = io.BytesIO()
    fig.tight_layout()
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
            f"| {name} | {m['tp']} | {m['fn']} | {m['fp']} | {fmt(m['precision'])} | {fmt(m['recall'])} | {fmt(m['f1'])} |"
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
    p = getattr(lot, "params", scenario.lot)
    layout = p.layout if p.layout != "mixed" or not p.row_types else "mixed (" + ", ".join(p.row_types) + ")"
    drawn = " drawn at random:" if scenario.lot.layout == "random" and not scenario.layout_file else ""
    return f"Lot:{drawn} layout `{layout}`, {len(lot.spots)} spots, {len(lot.vehicles)} vehicles"


def _dead_reckoning_line(metrics: dict) -> list[str]:
    loc = metrics.get("localisation", {})
    dr = loc.get("dead_reckoning")
    if not dr:
        return []
    return [
        f"Dead reckoning alone (the EKF on odometry and IMU): ATE RMSE {fmt(dr.get('ate_rmse_m'))} m, final drift "
        f"{fmt(dr.get('final_drift_m'))} m; SLAM is {fmt(loc.get('ate_improvement'), 1)}× better."
    ]


def report_markdown(scenario, metrics: dict, result) -> str:
    mk = metrics.get("markings", {})
    loc = metrics.get("localisation", {}).get("stack", {})
    ctl = metrics.get("control", {})
    run = metrics.get("run", {})
    timing = run.get("timing_s", {})
    total = sum(v for k, v in timing.items() if "." not in k) or 1.0
    lines = [
        f"# spr run: {scenario.name} (seed {scenario.seed})",
        "",
        f"{_lot_line(scenario, result.lot)}; "
        f"appearance `{scenario.appearance.preset}`; segmenter `{scenario.stack.perception.segmenter}`; "
        f"SLAM {'on' if scenario.stack.localisation.slam else 'off'}.",
        f"Simulated {fmt(run.get('sim_time_s'), 1)} s in {fmt(run.get('wall_time_s'), 1)} s wall "
        f"(real-time factor {fmt(run.get('real_time_factor'), 2)}); patrol completed: {run.get('patrol_completed')}.",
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
        f"ATE RMSE {fmt(loc.get('ate_rmse_m'))} m, heading RMSE {fmt(loc.get('heading_rmse_rad'), 4)} rad, final drift "
        f"{fmt(loc.get('final_drift_m'))} m; cross-track RMSE (true path vs route) {fmt(ctl.get('cross_track_rmse_m'))} m.",
        *_dead_reckoning_line(metrics),
        "",
        "## Where the time went",
        "",
        "| component | wall [s] | share |",
        "| --- | --- | --- |",
    ]
    for k, v in sorted(timing.items(), key=lambda kv: -kv[1]):
        if "." in k:
            continue
        lines.append(f"| {k} | {v:.2f} | {100 * v / total:.0f} % |")
    faults = run.get("faults", [])
    lines += ["", "## Faults", ""]
    lines += [f"- {t:.2f} s, {src}: {cause}" for t, src, cause in faults] or ["none"]
    return "\n".join(lines) + "\n"
