"""Cameras through OpenCV: a ``VideoCapture`` index, a video file, or a GStreamer pipeline string.

The driver takes an already-open capture object (anything with ``read() -> (ok, frame_bgr)``), so it
can be tested with a file; :func:`open_capture` opens one from the config's ``source``. Frames come
out as :class:`robot.hal.CameraImage` in RGB with the calibrated intrinsics from the robot config
(rescaled if the device delivers another resolution) and the mount as extrinsics.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import cv2
import numpy as np

from robot.hal import CameraImage, CameraIntrinsics, HardwareFault, Mount


class Capture(Protocol):
    def read(self) -> tuple[bool, np.ndarray | None]: ...

    def release(self) -> None: ...


def open_capture(source: int | str) -> Capture:
    """Open ``source``: an int (or digit string) is a device index, a string with ``!`` a GStreamer
    pipeline, anything else a file or URL. Raises :class:`HardwareFault` naming the source."""
    if isinstance(source, str) and source.isdigit():
        source = int(source)
    if isinstance(source, str) and "!" in source:
        cap = cv2.VideoCapture(source, cv2.CAP_GSTREAMER)
    else:
        cap = cv2.VideoCapture(source)
    if not cap.isOpened():
        raise HardwareFault(f"camera source {source!r} could not be opened by OpenCV")
    return cap


class OpenCvCamera:
    def __init__(
        self,
        capture: Capture,
        name: str,
        intrinsics: CameraIntrinsics,
        mount: Mount,
        clock: Callable[[], float],
        timeout: float = 0.5,
    ) -> None:
        self.capture = capture
        self.name = name
        self.intrinsics = intrinsics
        self.mount = mount
        self.clock = clock
        self.timeout = timeout
        self.failures = 0
        self.last_stamp = -1.0
        self._start = clock()

    def grab(self) -> CameraImage | None:
        """Read one frame; None (and a counted failure) when the device gives nothing."""
        ok, frame = self.capture.read()
        if not ok or frame is None or frame.ndim != 3:
            self.failures += 1
            return None
        h, w = frame.shape[:2]
        intr = (
            self.intrinsics
            if (w, h) == (self.intrinsics.width, self.intrinsics.height)
            else self.intrinsics.scaled(w, h)
        )
        self.last_stamp = self.clock()
        rgb = cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
        return CameraImage(
            stamp=self.last_stamp, name=self.name, image=rgb, intrinsics=intr, extrinsics=self.mount
        )

    def silent(self) -> bool:
        ref = self.last_stamp if self.last_stamp >= 0 else self._start
        return self.clock() - ref > self.timeout

    def close(self) -> None:
        self.capture.release()
