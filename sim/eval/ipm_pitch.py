"""IPM pitch sensitivity: how far a pitch error of the camera mount moves ground points, analytically
and on rendered frames (``spr eval ipm-pitch``)."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from perception.camera import pixel_to_ground, project_points
from perception.geometry import CameraIntrinsics, Mount
from sim.eval.frames import EvalSpec, _in_image, eval_cameras, render_frames, visible_endpoints
from sim.eval.perception import _FixedMask, make_segmenters


# ------------------------------------------------------------------------------------------ IPM pitch
def pitch_error_analytic(
    mount: Mount, intr: CameraIntrinsics, offset_deg: float, distances: Sequence[float], lateral: float = 0.0
) -> np.ndarray:
    """Ground position error [m] of points ``distances`` [m] ahead of the camera's ground point (and
    ``lateral`` [m] to its left) when IPM uses a mount pitched ``offset_deg`` more than the true one; NaN
    where the point is off the image or the offset ray misses the ground."""
    c, s = math.cos(mount.yaw), math.sin(mount.yaw)
    d = np.asarray(distances, dtype=float)
    pts = np.c_[mount.x + c * d - s * lateral, mount.y + s * d + c * lateral, np.zeros(len(d))]
    uv = project_points(pts, intr, mount)
    uv[~_in_image(uv, intr, 0.0)] = np.nan
    off = replace(mount, pitch=mount.pitch + math.radians(offset_deg))
    xy = pixel_to_ground(uv, intr, off)
    return np.linalg.norm(xy - pts[:, :2], axis=1)


def pitch_error_closed_form(height: float, offset_deg: float, distances: Sequence[float]) -> np.ndarray:
    """|h / tan(atan(h/d) + δ) − d| [m] along the camera's centre column (no roll); NaN past the
    horizon."""
    d = np.asarray(distances, dtype=float)
    ang = np.arctan2(height, d) + math.radians(offset_deg)
    with np.errstate(divide="ignore", invalid="ignore"):
        est = np.where(ang > 1e-6, height / np.tan(ang), np.nan)
    return np.abs(est - d)


@dataclass(frozen=True)
class PitchSpec:
    """offsets_deg: pitch offsets; distances: bin edges [m] from the camera's ground point; frames and
    seed for the rendered part (default appearance); segmenter: classical | cnn | gt (the label mask)."""

    offsets_deg: tuple[float, ...] = (-3.0, -2.0, -1.0, -0.5, 0.0, 0.5, 1.0, 2.0, 3.0)
    distances: tuple[float, ...] = (1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0)
    frames: int = 20
    seed: int = 0
    segmenter: str = "classical"
    model: str = ""
    match_radius: float = 0.15


def ipm_pitch(spec: PitchSpec, progress: Callable[[int, int], None] | None = None, frames=None) -> dict:
    """Marking position error vs pitch offset and distance: analytic and rendered (see module doc).

    Rendered: each frame is segmented once; the pipeline runs with the mount pitched by each offset. A
    detected line endpoint is tied to a visible GT marking endpoint (:func:`visible_endpoints`) by
    re-projecting it to the image with the offset mount and back to the ground with the true mount (within
    ``match_radius``); its error is its distance from that GT endpoint, binned by the GT endpoint's
    distance from the camera. ``analytic_same_points``: the pure camera-model error of the same points.
    ``frames``: use these :class:`Frame` objects instead of rendering ``spec.frames`` new ones.
    """
    from perception.pipeline import Pipeline
    from robot.stack import PerceptionConfig, pipeline_config_for

    edges = np.asarray(spec.distances, dtype=float)
    mids = list(edges)
    cams = eval_cameras(depth=False)
    mount0, intr0 = cams[0].mount.to_mount(), cams[0].intrinsics()
    analytic = {
        f"{o:+.1f}": {
            "centre": [
                None if not np.isfinite(e) else round(float(e), 4)
                for e in pitch_error_analytic(mount0, intr0, o, mids)
            ],
            "closed_form": [
                None if not np.isfinite(e) else round(float(e), 4)
                for e in pitch_error_closed_form(mount0.z, o, mids)
            ],
        }
        for o in spec.offsets_deg
    }
    seg = None
    if spec.segmenter != "gt":
        segs, status = make_segmenters(spec.model)
        if spec.segmenter not in segs:
            raise ValueError(f"segmenter {spec.segmenter!r}: {status.get(spec.segmenter, 'unknown')}")
        seg = segs[spec.segmenter]
    settings = PerceptionConfig()
    errs = {o: [[] for _ in edges] for o in spec.offsets_deg}
    model_errs = {o: [[] for _ in edges] for o in spec.offsets_deg}
    found = {o: np.zeros(len(edges), np.int64) for o in spec.offsets_deg}
    total = np.zeros(len(edges), np.int64)
    dist_sum = np.zeros(len(edges))
    ev = EvalSpec(frames=spec.frames, appearance="default", seed=spec.seed)
    done = 0
    for fr in render_frames(ev, cams) if frames is None else frames:
        cfg = pipeline_config_for(fr.mount, settings)
        gt_ends = visible_endpoints(fr, cfg.bev)
        mask = fr.gt if seg is None else seg.segment(fr.image)
        cam_xy = np.array([fr.mount.x, fr.mount.y])
        gt_dist = np.linalg.norm(gt_ends - cam_xy, axis=1)
        bins = np.clip(np.searchsorted(edges, gt_dist), 0, len(edges) - 1)
        np.add.at(total, bins, 1)
        np.add.at(dist_sum, bins, gt_dist)
        for o in spec.offsets_deg:
            off = replace(fr.mount, pitch=fr.mount.pitch + math.radians(o))
            res = Pipeline(cfg, _FixedMask(mask)).step(fr.image, fr.intrinsics, off)
            if not len(res.lines) or not len(gt_ends):
                continue
            ends = np.array([p for s in res.lines for p in (s.p0, s.p1)])
            uv = project_points(np.c_[ends, np.zeros(len(ends))], fr.intrinsics, off)
            back = pixel_to_ground(uv, fr.intrinsics, fr.mount)
            dist = np.linalg.norm(back[:, None] - gt_ends[None], axis=2)
            dist[~np.isfinite(dist)] = np.inf
            # the same GT points through the pure camera model: project with the true mount, IPM with the
            # offset one
            gt_uv = project_points(np.c_[gt_ends, np.zeros(len(gt_ends))], fr.intrinsics, fr.mount)
            ideal = pixel_to_ground(gt_uv, fr.intrinsics, off)
            taken = set()
            for k in np.argsort(dist.min(axis=1)):
                j = int(np.argmin(dist[k]))
                if dist[k, j] > spec.match_radius or j in taken:
                    continue
                taken.add(j)
                errs[o][bins[j]].append(float(np.linalg.norm(ends[k] - gt_ends[j])))
                model_errs[o][bins[j]].append(float(np.linalg.norm(ideal[j] - gt_ends[j])))
                found[o][bins[j]] += 1
        done += 1
        if progress is not None:
            progress(done, spec.frames)
    rendered = {
        f"{o:+.1f}": {
            "median": [round(float(np.median(e)), 4) if e else None for e in errs[o]],
            "analytic_same_points": [round(float(np.median(e)), 4) if e else None for e in model_errs[o]],
            "n": [len(e) for e in errs[o]],
            "found": [
                round(float(found[o][i] / total[i]), 3) if total[i] else None for i in range(len(edges))
            ],
        }
        for o in spec.offsets_deg
    }
    return {
        "camera": {
            "name": cams[0].name,
            "height_m": mount0.z,
            "pitch_deg": round(math.degrees(mount0.pitch), 2),
            "resolution": f"{intr0.width}x{intr0.height}",
            "hfov_deg": cams[0].hfov_deg,
        },
        "segmenter": spec.segmenter,
        "frames": done,
        "distances_m": list(map(float, edges)),
        "distance_bins": "rendered: GT endpoint distance d from the camera ground point, "
        "bin = first edge >= d",
        "gt_endpoints_per_bin": total.tolist(),
        "mean_distance_m": [
            round(float(dist_sum[i] / total[i]), 3) if total[i] else None for i in range(len(edges))
        ],
        "analytic": analytic,
        "rendered": rendered,
    }


def plot_ipm_pitch(result: dict, path) -> None:
    """Error [m] vs distance [m], one curve per pitch offset: analytic lines, rendered markers."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = result["distances_m"]
    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=120)
    cmap = plt.get_cmap("coolwarm")
    keys = list(result["analytic"])
    for i, k in enumerate(keys):
        col = cmap(i / max(1, len(keys) - 1))
        a = [np.nan if v is None else v for v in result["analytic"][k]["centre"]]
        ax.plot(d, a, "-", color=col, label=f"{k}°")
        r = [np.nan if v is None else v for v in result["rendered"][k]["median"]]
        x = [np.nan if v is None else v for v in result["mean_distance_m"]]
        ax.plot(x, r, "o", color=col, ms=4)
    ax.set_yscale("symlog", linthresh=0.01)
    ax.set_xlabel("distance from the camera's ground point [m]")
    ax.set_ylabel("marking position error [m]")
    cam = result["camera"]
    ax.set_title(
        f"IPM pitch sensitivity (h = {cam['height_m']} m, pitch {cam['pitch_deg']}°): "
        "lines analytic, dots rendered",
        fontsize=9,
    )
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(title="pitch offset", fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(str(path))
    plt.close(fig)
