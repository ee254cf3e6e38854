import time

import cv2
import numpy as np
import pytest

from robot.drivers.camera import OpenCvCamera, open_capture
from robot.hal import CameraIntrinsics, HardwareFault, Mount


def _video(path, n=5, size=(64, 48)):
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, size)
    assert vw.isOpened()
    for i in range(n):
        img = np.zeros((size[1], size[0], 3), np.uint8)
        img[:, :, 2] = 200  # red in BGR
        img[:, : 8 + 4 * i, 1] = 255
        vw.write(img)
    vw.release()


def test_file_source_gives_rgb_frames_with_rescaled_intrinsics(tmp_path):
    path = tmp_path / "cam.avi"
    _video(path)
    intr = CameraIntrinsics.from_fov(128, 96, 90.0)
    cam = OpenCvCamera(open_capture(str(path)), "front", intr, Mount(z=1.0), time.monotonic)
    frames = [cam.grab() for _ in range(5)]
    assert all(f is not None for f in frames)
    f = frames[0]
    assert f.image.shape == (48, 64, 3) and f.name == "front"
    assert f.image[:, -1, 0].mean() > 150  # red channel first: converted to RGB
    assert (f.intrinsics.width, f.intrinsics.height) == (64, 48)
    assert f.intrinsics.fx == pytest.approx(intr.fx / 2)
    assert cam.grab() is None and cam.failures == 1  # end of file: counted, not raised
    cam.close()


def test_unopenable_source_names_itself(tmp_path):
    with pytest.raises(HardwareFault, match=r"nope\.avi"):
        open_capture(str(tmp_path / "nope.avi"))
