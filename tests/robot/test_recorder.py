import shutil
import subprocess

import numpy as np
import pytest

from perception.geometry import Pose2
from robot.recorder import NullRecorder, RerunRecorder


def _log_some(rec):
    for i in range(3):
        rec.set_time(0.1 * i)
        rec.log_camera("front", np.zeros((48, 64, 3), np.uint8), np.ones((48, 64), np.uint8))
        rec.log_bev(np.zeros((20, 30), np.uint8), [np.array([[0, 0], [10, 10]])])
        rec.log_pose("true", Pose2(i, 0.0, 0.0))
        rec.log_pose("estimated", Pose2(i, 0.1, 0.0))
        rec.log_map([np.array([[0, 0], [1, 1]])], [(np.array([[0, 0], [1, 0], [1, 1], [0, 1]]), True)], [])
    rec.close()


def test_null_recorder_accepts_everything():
    _log_some(NullRecorder())


def test_rerun_recording_is_written_atomically_and_readable(tmp_path):
    path = tmp_path / "run.rrd"
    rec = RerunRecorder(path)
    assert not path.exists()  # only the .part file while recording
    _log_some(rec)
    assert path.exists() and not (tmp_path / "run.rrd.part").exists()
    assert path.read_bytes()[:4] == b"RRF2"
    cli = shutil.which("rerun")
    if cli is None:
        pytest.skip("rerun CLI not on PATH")
    out = subprocess.run([cli, "rrd", "print", str(path)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    for entity in ("/camera/front/rgb", "/bev/segments", "/map/true/trail", "/map/spots"):
        assert entity in out.stdout
