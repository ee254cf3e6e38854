"""Visualisation sinks at the edge (docs/architecture.md, Rules): a rerun recorder and a null object with
the same methods.

The stack and the runners call these methods unconditionally; with :class:`NullRecorder` they cost
nothing, so there is no ``if visualize:`` anywhere else. rerun is imported only by
:class:`RerunRecorder`.

What a recording holds (timeline ``sim_time``, seconds of the robot's clock) and what it costs:

* ``/camera/<name>/rgb`` (JPEG) and ``/camera/<name>/mask``, ``/bev/<name>/mask`` and
  ``/bev/<name>/segments``: every ``image_rate_hz``, at half resolution;
* ``/map/<pose>/pose`` (an arrow: position and heading) and ``/map/<pose>/trail`` for ``true`` and
  ``estimated``: every ``pose_rate_hz``; the trail is logged as one short segment per sample, and the
  blueprint shows all of a trail's segments up to the time cursor, so the recording grows with the
  length of the patrol, not with its square;
* ``/map/markings``, ``/map/spots``, ``/map/vehicles``: the whole map every ``map_period`` seconds
  (the map changes everywhere as it merges, so a layer is replaced, not appended to);
* static, once: the segmentation class colours, every layer's colour and line width, the blueprint.
"""

from __future__ import annotations

import math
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

# Colours of the map layers (RGB), shared with map.png
POSE_COLORS = {"true": (40, 200, 40), "estimated": (255, 120, 0)}
MARKING_COLOR = (240, 240, 240)
SPOT_COLORS = {False: (60, 200, 90), True: (230, 60, 60)}  # occupied?
VEHICLE_COLOR = (90, 190, 230)
SEGMENT_COLOR = (255, 200, 0)


class NullRecorder:
    """Does nothing, with the recorder's interface. ``active`` tells callers whether logging anything is
    worth computing; ``map_due(t)`` whether the recorder wants the map layers at time ``t`` [s]."""

    active = False

    def set_time(self, t: float) -> None:
        pass

    def map_due(self, t: float) -> bool:
        return False

    def log_camera(self, name: str, rgb: np.ndarray, mask: np.ndarray | None = None) -> None:
        pass

    def log_bev(self, name: str, bev: np.ndarray, segments_px: Sequence[np.ndarray] = ()) -> None:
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

    def close(self) -> None:
        pass


class RerunRecorder(NullRecorder):
    """Writes a ``.rrd`` file with a blueprint: one view per camera (image + mask), one per BEV (mask +
    detected segments), and the map (markings, spots, vehicles, true and estimated pose with their
    trails).

    ``cameras``: the camera names to lay out views for (others still get logged); ``image_rate_hz``,
    ``pose_rate_hz``: at most this many images per camera / poses per pose entity a second;
    ``map_period`` [s]: how often the map layers are logged. The file is written to a temporary name and
    renamed on :meth:`close`, so an interrupted run leaves no half-written recording.
    """

    active = True

    def __init__(
        self,
        path: str | Path,
        cameras: Sequence[str] = (),
        application_id: str = "spr-twin",
        image_rate_hz: float = 1.0,
        pose_rate_hz: float = 10.0,
        map_period: float = 2.0,
    ) -> None:
        import rerun as rr

        for name, v in (("image_rate_hz", image_rate_hz), ("pose_rate_hz", pose_rate_hz)):
            if not v > 0:
                raise ValueError(f"RerunRecorder: {name} must be > 0, got {v}")
        if not map_period > 0:
            raise ValueError(f"RerunRecorder: map_period must be > 0, got {map_period}")
        self._rr = rr
        self.path = Path(path)
        self._tmp = self.path.with_name(self.path.name + ".part")
        self.rec = rr.RecordingStream(application_id)
        self.rec.save(self._tmp, default_blueprint=self.blueprint(cameras))
        self._image_period = 1.0 / image_rate_hz
        self._pose_period = 1.0 / pose_rate_hz
        self._map_period = float(map_period)
        self._last: dict[str, float] = {}
        self._trail_end: dict[str, tuple[float, float]] = {}
        self._t = 0.0
        self._log_static()

    @staticmethod
    def blueprint(cameras: Sequence[str] = ()):
        """The layout: cameras and BEVs on the left (one tab per camera), the map on the right with the
        trails shown from the start of the recording up to the time cursor."""
        import rerun.blueprint as rrb

        whole_trail = rrb.VisibleTimeRange(
            "sim_time",
            start=rrb.TimeRangeBoundary.infinite(),
            end=rrb.TimeRangeBoundary.cursor_relative(),
        )
        if cameras:
            cams = rrb.Tabs(*[rrb.Spatial2DView(name=f"camera {n}", origin=f"/camera/{n}") for n in cameras])
            bevs = rrb.Tabs(*[rrb.Spatial2DView(name=f"BEV {n}", origin=f"/bev/{n}") for n in cameras])
        else:
            cams = rrb.Spatial2DView(name="cameras", origin="/camera")
            bevs = rrb.Spatial2DView(name="BEV", origin="/bev")
        return rrb.Blueprint(
            rrb.Horizontal(
                rrb.Vertical(cams, bevs),
                rrb.Spatial2DView(
                    name="map: true (green) and estimated (orange) pose",
                    origin="/map",
                    overrides={f"/map/{p}/trail": whole_trail for p in POSE_COLORS},
                ),
                column_shares=[1, 2],
            ),
            collapse_panels=True,
        )

    def _log_static(self) -> None:
        rr, log = self._rr, self.rec.log
        annotation = rr.AnnotationContext([(int(c), c.name.lower(), CLASS_COLORS[c]) for c in SegClass])
        log("/", annotation, static=True)
        for entity, colour in POSE_COLORS.items():
            log(
                f"map/{entity}/trail", rr.LineStrips2D.from_fields(colors=[colour], radii=[0.04]), static=True
            )
            log(f"map/{entity}/pose", rr.Arrows2D.from_fields(colors=[colour], radii=[0.06]), static=True)
        log("map/markings", rr.LineStrips2D.from_fields(colors=[MARKING_COLOR], radii=[0.05]), static=True)
        log("map/spots", rr.LineStrips2D.from_fields(radii=[0.04]), static=True)
        log("map/vehicles", rr.LineStrips2D.from_fields(colors=[VEHICLE_COLOR], radii=[0.03]), static=True)

    # ------------------------------------------------------------------------------------------ timing
    def set_time(self, t: float) -> None:
        self._t = float(t)
        self.rec.set_time("sim_time", duration=self._t)

    def _due(self, key: str, period: float) -> bool:
        if self._t - self._last.get(key, -math.inf) < period - 1e-9:
            return False
        self._last[key] = self._t
        return True

    def map_due(self, t: float) -> bool:
        self._t = float(t)
        return self._due("map", self._map_period)

    # ------------------------------------------------------------------------------------------ layers
    def log_camera(self, name: str, rgb: np.ndarray, mask: np.ndarray | None = None) -> None:
        if not self._due(f"camera/{name}", self._image_period):
            return
        rr = self._rr
        img = rr.Image(np.ascontiguousarray(rgb[::2, ::2])).compress(jpeg_quality=80)
        self.rec.log(f"camera/{name}/rgb", img)
        if mask is not None:
            seg = rr.SegmentationImage(np.ascontiguousarray(mask[::2, ::2]), opacity=0.5)
            self.rec.log(f"camera/{name}/mask", seg)

    def log_bev(self, name: str, bev: np.ndarray, segments_px: Sequence[np.ndarray] = ()) -> None:
        if not self._due(f"bev/{name}", self._image_period):
            return
        rr = self._rr
        self.rec.log(f"bev/{name}/mask", rr.SegmentationImage(np.ascontiguousarray(bev[::2, ::2])))
        strips = 0.5 * _strips(segments_px)
        self.rec.log(f"bev/{name}/segments", rr.LineStrips2D(strips, colors=[SEGMENT_COLOR], radii=1.5))

    def log_pose(self, entity: str, pose: Pose2) -> None:
        """``entity``: ``true`` or ``estimated``."""
        if not self._due(f"pose/{entity}", self._pose_period):
            return
        rr = self._rr
        xy = (float(pose.x), float(pose.y))
        prev = self._trail_end.get(entity)
        self._trail_end[entity] = xy
        if prev is not None:
            self.rec.log(f"map/{entity}/trail", rr.LineStrips2D(np.array([[prev, xy]], np.float32)))
        heading = 0.8 * np.array([math.cos(pose.yaw), math.sin(pose.yaw)], np.float32)
        self.rec.log(f"map/{entity}/pose", rr.Arrows2D(origins=[xy], vectors=[heading]))

    def log_map(self, segments=(), spots=(), vehicles=()) -> None:
        rr = self._rr
        self.rec.log("map/markings", rr.LineStrips2D(_strips(segments)))
        spots = list(spots)
        rings = _strips([_ring(p) for p, _ in spots], 5)
        self.rec.log("map/spots", rr.LineStrips2D(rings, colors=[SPOT_COLORS[bool(o)] for _, o in spots]))
        self.rec.log("map/vehicles", rr.LineStrips2D(_strips([_ring(v) for v in vehicles], 5)))

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()
        if self._tmp.exists():
            self._tmp.replace(self.path)


def _ring(polygon) -> np.ndarray:
    p = np.asarray(polygon, np.float32).reshape(-1, 2)
    return np.vstack([p, p[:1]])


def _strips(lines, n: int = 2) -> np.ndarray:
    """Polylines of ``n`` points each as one (N, n, 2) float32 array (rerun converts it in one go)."""
    lines = list(lines)
    if not lines:
        return np.zeros((0, n, 2), np.float32)
    return np.asarray(lines, np.float32).reshape(len(lines), -1, 2)
