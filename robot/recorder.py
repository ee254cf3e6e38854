"""Visualisation sinks at the edge (docs/architecture.md, Rules): a rerun recorder and a null object with
the same methods.

The stack and the runners call these methods unconditionally; with :class:`NullRecorder` they cost
nothing, so there is no ``if visualize:`` anywhere else. rerun is imported only by
:class:`RerunRecorder`.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from perception.geometry import Pose2
from perception.types import SegClass

# Class colours shared by the recording and the pictures (RGB).
CLASS_COLORS = {
    SegClass.GROUND: (60, 60, 60),
    SegClass.MARKING: (255, 255, 255),
    SegClass.VEHICLE: (230, 60, 60),
    SegClass.OTHER: (70, 140, 230),
}


class NullRecorder:
    """Does nothing, with the recorder's interface. ``active`` tells callers whether logging anything is
    worth computing."""

    active = False

    def set_time(self, t: float) -> None:
        pass

    def log_camera(self, name: str, rgb: np.ndarray, mask: np.ndarray | None = None) -> None:
        pass

    def log_bev(self, bev: np.ndarray, segments_px: Sequence[np.ndarray] = ()) -> None:
        pass

    def log_pose(self, entity: str, pose: Pose2) -> None:
        pass

    def log_map(
        self,
        segments: Iterable[np.ndarray] = (),
        spots: Iterable[tuple[np.ndarray, bool]] = (),
        vehicles: Iterable[np.ndarray] = (),
    ) -> None:
        pass

    def log_points(self, entity: str, pts: np.ndarray) -> None:
        pass

    def log_scalar(self, entity: str, value: float) -> None:
        pass

    def close(self) -> None:
        pass


class RerunRecorder(NullRecorder):
    """Writes a ``.rrd`` file with a blueprint: camera + mask, BEV with segments, map, poses.

    The file is written to a temporary name and renamed on :meth:`close`, so an interrupted run
    leaves no half-written recording. Images are kept small enough for a whole patrol: each camera and
    the BEV are logged at most ``image_rate_hz``, at half resolution, RGB as JPEG.
    """

    active = True

    def __init__(
        self, path: str | Path, application_id: str = "spr-twin", image_rate_hz: float = 1.0
    ) -> None:
        import rerun as rr
        import rerun.blueprint as rrb

        self._rr = rr
        self.path = Path(path)
        self._tmp = self.path.with_name(self.path.name + ".part")
        self.rec = rr.RecordingStream(application_id)
        blueprint = rrb.Blueprint(
            rrb.Horizontal(
                rrb.Vertical(
                    rrb.Spatial2DView(name="camera + mask", origin="/camera"),
                    rrb.Spatial2DView(name="BEV + segments", origin="/bev"),
                ),
                rrb.Spatial2DView(name="map (true vs estimated pose)", origin="/map"),
                column_shares=[1, 2],
            ),
            collapse_panels=True,
        )
        self.rec.save(self._tmp, default_blueprint=blueprint)
        annotation = rr.AnnotationContext([(int(c), c.name.lower(), CLASS_COLORS[c]) for c in SegClass])
        self.rec.log("/", annotation, static=True)
        self._trail: dict[str, list[tuple[float, float]]] = {}
        self._image_period = 1.0 / image_rate_hz
        self._last_image: dict[str, float] = {}
        self._t = 0.0

    def set_time(self, t: float) -> None:
        self._t = float(t)
        self.rec.set_time("sim_time", duration=float(t))

    def _due(self, key: str) -> bool:
        if self._t - self._last_image.get(key, -np.inf) < self._image_period - 1e-9:
            return False
        self._last_image[key] = self._t
        return True

    def log_camera(self, name: str, rgb: np.ndarray, mask: np.ndarray | None = None) -> None:
        if not self._due(f"camera/{name}"):
            return
        rr = self._rr
        self.rec.log(
            f"camera/{name}/rgb", rr.Image(np.ascontiguousarray(rgb[::2, ::2])).compress(jpeg_quality=80)
        )
        if mask is not None:
            self.rec.log(
                f"camera/{name}/mask", rr.SegmentationImage(np.ascontiguousarray(mask[::2, ::2]), opacity=0.5)
            )

    def log_bev(self, bev: np.ndarray, segments_px: Sequence[np.ndarray] = ()) -> None:
        if not self._due("bev"):
            return
        rr = self._rr
        self.rec.log("bev/mask", rr.SegmentationImage(np.ascontiguousarray(bev[::2, ::2])))
        strips = [0.5 * np.asarray(s, dtype=np.float32).reshape(-1, 2) for s in segments_px]
        self.rec.log("bev/segments", rr.LineStrips2D(strips, colors=[(255, 200, 0)] * len(strips), radii=1.5))

    def log_pose(self, entity: str, pose: Pose2) -> None:
        rr = self._rr
        trail = self._trail.setdefault(entity, [])
        trail.append((pose.x, pose.y))
        colour = (0, 200, 0) if "true" in entity else (255, 120, 0)
        self.rec.log(
            f"map/{entity}/trail",
            rr.LineStrips2D([np.asarray(trail, np.float32)], colors=[colour], radii=0.04),
        )
        heading = np.array(
            [[pose.x, pose.y], [pose.x + 0.8 * np.cos(pose.yaw), pose.y + 0.8 * np.sin(pose.yaw)]]
        )
        self.rec.log(
            f"map/{entity}/heading",
            rr.LineStrips2D([heading.astype(np.float32)], colors=[colour], radii=0.06),
        )

    def log_map(self, segments=(), spots=(), vehicles=()) -> None:
        rr = self._rr
        segs = [np.asarray(s, np.float32).reshape(-1, 2) for s in segments]
        self.rec.log("map/markings", rr.LineStrips2D(segs, colors=[(240, 240, 240)] * len(segs), radii=0.05))
        spots = list(spots)
        rings = [np.vstack([np.asarray(p, np.float32), np.asarray(p, np.float32)[:1]]) for p, _ in spots]
        cols = [(230, 60, 60) if occ else (60, 200, 90) for _, occ in spots]
        self.rec.log("map/spots", rr.LineStrips2D(rings, colors=cols, radii=0.04))
        vrings = [np.vstack([np.asarray(v, np.float32), np.asarray(v, np.float32)[:1]]) for v in vehicles]
        self.rec.log(
            "map/vehicles", rr.LineStrips2D(vrings, colors=[(120, 160, 255)] * len(vrings), radii=0.03)
        )

    def log_points(self, entity: str, pts: np.ndarray) -> None:
        self.rec.log(entity, self._rr.Points2D(np.asarray(pts, np.float32).reshape(-1, 2), radii=0.03))

    def log_scalar(self, entity: str, value: float) -> None:
        self.rec.log(entity, self._rr.Scalars(float(value)))

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()
        if self._tmp.exists():
            self._tmp.replace(self.path)
