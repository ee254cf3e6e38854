import shutil
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from perception.geometry import Pose2
from robot.recorder import NullRecorder, RerunRecorder

SQUARE = np.array([[0, 0], [1, 0], [1, 1], [0, 1]])


def _log_some(rec):
    for i in range(3):
        rec.set_time(0.1 * i)
        rec.log_camera("front", np.zeros((48, 64, 3), np.uint8), np.ones((48, 64), np.uint8))
        rec.log_bev("front", np.zeros((20, 30), np.uint8), [np.array([[0, 0], [10, 10]])])
        rec.log_pose("true", Pose2(i, 0.0, 0.0))
        rec.log_pose("estimated", Pose2(i, 0.1, 0.0))
        if rec.map_due(0.1 * i):
            rec.log_map([np.array([[0, 0], [1, 1]])], [(SQUARE, True)], [])
    rec.close()


def _rows(path):
    """entity -> [(sim_time [s] or None for static, {component: value})] of the recording."""
    from rerun.chunk import RrdReader

    out = defaultdict(list)
    for chunk in RrdReader(path).stream().to_chunks():
        rb = chunk.to_record_batch()
        names = rb.schema.names
        times = (
            rb.column("sim_time").cast(pa.int64()).to_pylist()
            if "sim_time" in names
            else [None] * rb.num_rows
        )
        data = {n: rb.column(n).to_pylist() for n in names if ":" in n}
        for i, t in enumerate(times):
            out[chunk.entity_path].append(
                (None if t is None else t * 1e-9, {n: v[i] for n, v in data.items()})
            )
    return out


def test_null_recorder_accepts_everything():
    rec = NullRecorder()
    assert not rec.map_due(0.0)
    _log_some(rec)


def test_rerun_recording_is_written_atomically_and_readable(tmp_path):
    path = tmp_path / "run.rrd"
    rec = RerunRecorder(path, cameras=("front",))
    assert not path.exists()  # only the .part file while recording
    _log_some(rec)
    assert path.exists() and not (tmp_path / "run.rrd.part").exists()
    assert path.read_bytes()[:4] == b"RRF2"
    cli = shutil.which("rerun") or shutil.which("rerun", path=str(Path(sys.executable).parent))
    if cli is None:
        pytest.skip("rerun CLI not installed")
    out = subprocess.run([cli, "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    out = subprocess.run([cli, "rrd", "print", str(path)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    for entity in ("/camera/front/rgb", "/bev/front/segments", "/map/true/trail", "/map/spots"):
        assert entity in out.stdout


def test_the_recording_grows_with_the_patrol_not_its_square(tmp_path):
    """A 60 s patrol at a 4 ms tick: each trail row is one short segment, static data is logged once, and
    the map layers are re-logged at their own rate."""
    path = tmp_path / "long.rrd"
    rec = RerunRecorder(path, pose_rate_hz=10.0, map_period=5.0)
    for k in range(15_000):
        t = 0.004 * k
        rec.set_time(t)
        rec.log_pose("estimated", Pose2(0.5 * t, 0.0, 0.0))
        if rec.map_due(t):
            rec.log_map([np.array([[0, 0], [1, 1]])] * 50, [(SQUARE, False)], [SQUARE])
    rec.close()
    rows = _rows(path)
    trail = [r for t, r in rows["/map/estimated/trail"] if t is not None]
    assert len(trail) == 599  # 10 Hz for 60 s: one segment between two samples
    assert all(len(r["LineStrips2D:strips"]) == 1 and len(r["LineStrips2D:strips"][0]) == 2 for r in trail)
    first, last = trail[0]["LineStrips2D:strips"][0], trail[-1]["LineStrips2D:strips"][0]
    assert np.allclose(first, [[0.0, 0.0], [0.05, 0.0]]) and last[1][0] == pytest.approx(0.5 * 59.9, abs=1e-4)
    static = [r for t, r in rows["/map/estimated/trail"] if t is None]
    assert len(static) == 1 and "LineStrips2D:colors" in static[0]  # colour and width once
    assert all("LineStrips2D:colors" not in r for r in trail)
    maps = [t for t, _ in rows["/map/markings"] if t is not None]
    assert maps == pytest.approx([5.0 * k for k in range(12)])  # every map_period


def test_poses_are_stamped_at_the_time_they_are_logged_at(tmp_path):
    path = tmp_path / "t.rrd"
    rec = RerunRecorder(path)
    rec.set_time(0.2)
    rec.log_pose("estimated", Pose2(1.0, 2.0, np.pi / 2))
    rec.set_time(0.204)  # the true pose of the next instant (the runner logs it after the physics step)
    rec.log_pose("true", Pose2(1.0, 2.1, 0.0))
    rec.close()
    rows = _rows(path)
    ((t_est, est),) = [r for r in rows["/map/estimated/pose"] if r[0] is not None]
    ((t_true, _),) = [r for r in rows["/map/true/pose"] if r[0] is not None]
    assert t_est == pytest.approx(0.2) and t_true == pytest.approx(0.204)
    assert est["Arrows2D:origins"] == [[1.0, 2.0]]
    assert est["Arrows2D:vectors"][0] == pytest.approx([0.0, 0.8], abs=1e-6)


def test_the_blueprint_shows_whole_trails_and_a_view_per_camera(tmp_path):
    from rerun.chunk import RrdReader

    path = tmp_path / "b.rrd"
    RerunRecorder(path, cameras=("left", "right")).close()
    (bp,) = RrdReader(path).blueprints()
    chunks = RrdReader(path).stream(store=bp).to_chunks()
    for trail in ("map/true/trail", "map/estimated/trail"):
        (ranges,) = [c for c in chunks if c.entity_path.endswith(f"overrides/{trail}/visualizers")]
        assert "VisibleTimeRanges:ranges" in ranges.to_record_batch().schema.names
    origins = set()
    for c in chunks:
        rb = c.to_record_batch()
        if "ViewBlueprint:space_origin" in rb.schema.names:
            origins.update(o for row in rb.column("ViewBlueprint:space_origin").to_pylist() for o in row)
    assert origins == {"/camera/left", "/camera/right", "/bev/left", "/bev/right", "/map"}


def test_bad_rates_are_refused(tmp_path):
    with pytest.raises(ValueError, match="pose_rate_hz"):
        RerunRecorder(tmp_path / "x.rrd", pose_rate_hz=0.0)
    with pytest.raises(ValueError, match="map_period"):
        RerunRecorder(tmp_path / "x.rrd", map_period=-1.0)
