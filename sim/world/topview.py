"""Top-down picture of a lot (matplotlib, Agg): paved area, structure, stalls with ids, vehicles, route."""

from __future__ import annotations

import io

import numpy as np

from sim.world.lot import Lot

_STATIC_COLOURS = {
    "curb": "#9a9a96",
    "island": "#7fa36b",
    "pole": "#303030",
    "building": "#b59f84",
    "fence": "#555555",
    "tree": "#2e6b2e",
}


def top_png(lot: Lot, dpi: int = 110, max_px: int = 2400) -> bytes:
    """PNG bytes of the lot seen from above, x east to the right, y north up; 1 m ≈ ``dpi``/… pixels."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure
    from matplotlib.patches import Polygon, Rectangle

    x0, y0, x1, y1 = lot.extent()
    pad = 1.0
    w, h = x1 - x0 + 2 * pad, y1 - y0 + 2 * pad
    scale = min(12.0 / max(w, h), max_px / dpi / max(w, h))
    fig = Figure(figsize=(w * scale, h * scale), dpi=dpi)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.set_xlim(x0 - pad, x1 + pad)
    ax.set_ylim(y0 - pad, y1 + pad)
    ax.set_aspect("equal")
    ax.axis("off")
    fig.patch.set_facecolor("#c9d2b8")
    bx0, by0, bx1, by1 = lot.bounds
    ax.add_patch(Rectangle((bx0, by0), bx1 - bx0, by1 - by0, color="#4a4a4c", zorder=0))
    pts_per_m = 72.0 * scale
    for s in lot.statics:
        ax.add_patch(
            Polygon(s.footprint, closed=True, color=_STATIC_COLOURS.get(s.kind, "#777777"), zorder=1)
        )
    occupied = {v.spot_id for v in lot.vehicles}
    for sp in lot.spots:
        colour = "#8a5a5a" if sp.id in occupied else "#5a6f8a"
        ax.add_patch(Polygon(sp.polygon, closed=True, color=colour, alpha=0.35, lw=0, zorder=2))
    for m in lot.markings:
        c = "#f2f2f0" if m.color == "white" else "#f0c419"
        ax.plot(
            [m.p0[0], m.p1[0]],
            [m.p0[1], m.p1[1]],
            color=c,
            lw=max(m.width * pts_per_m, 0.3),
            solid_capstyle="butt",
            zorder=3,
        )
    for v in lot.vehicles:
        ax.add_patch(Polygon(v.footprint(), closed=True, color=v.color, ec="black", lw=0.4, zorder=4))
    for sp in lot.spots:
        c = sp.center
        ax.text(
            c[0],
            c[1],
            sp.id,
            ha="center",
            va="center",
            fontsize=max(4.0, 0.8 * pts_per_m),
            color="white",
            weight="bold",
            zorder=6,
        )
    r = lot.route
    ax.plot(r[:, 0], r[:, 1], color="#33c3ff", lw=1.0, ls="--", zorder=5)
    st = lot.start
    ax.annotate(
        "",
        xy=(st.x + 2.0 * np.cos(st.yaw), st.y + 2.0 * np.sin(st.yaw)),
        xytext=(st.x, st.y),
        arrowprops=dict(arrowstyle="-|>", color="#33c3ff", lw=1.5),
        zorder=7,
    )
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, metadata={"Software": None})
    return buf.getvalue()
