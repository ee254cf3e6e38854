"""TUM trajectories: the format evo reads, read back by the inverse, resampled as the ATE resamples."""

import math

import numpy as np
import pytest

from sim.eval.metrics import localisation_metrics
from sim.eval.trajectory import read_tum, resample, tum_text


def test_tum_lines_are_timestamp_position_and_a_unit_quaternion(tmp_path):
    text = tum_text([0.004, 1.5], [[1.0, 2.0, math.pi / 2], [-3.0, 0.5, -math.pi]], "ground truth")
    lines = text.splitlines()
    assert lines[0] == "# ground truth" and lines[1] == "# timestamp tx ty tz qx qy qz qw"
    # yaw 90°: a rotation of 90° about z is (0, 0, sin 45°, cos 45°)
    assert lines[2] == "0.004000 1.000000 2.000000 0.000000 0.000000 0.000000 0.707107 0.707107"
    assert lines[3].split()[6:] == ["-1.000000", "0.000000"]


def test_read_tum_inverts_tum_text(tmp_path):
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.uniform(0.01, 0.1, 50))
    p = np.column_stack([rng.uniform(-50, 50, 50), rng.uniform(-50, 50, 50), rng.uniform(-3.1, 3.1, 50)])
    f = tmp_path / "a.tum"
    f.write_text(tum_text(t, p))
    t2, p2 = read_tum(f)
    np.testing.assert_allclose(t2, t, atol=5e-7)
    np.testing.assert_allclose(p2[:, :2], p[:, :2], atol=5e-7)
    np.testing.assert_allclose(np.angle(np.exp(1j * (p2[:, 2] - p[:, 2]))), 0.0, atol=2e-6)
    with pytest.raises(ValueError, match="8 columns"):
        (tmp_path / "b.tum").write_text("0 1 2 3\n")
        read_tum(tmp_path / "b.tum")


def test_resample_interpolates_inside_the_span_and_across_pi():
    t = [0.0, 1.0, 2.0]
    p = [[0.0, 0.0, 3.0], [1.0, 2.0, -3.0], [2.0, 0.0, -3.0]]  # yaw passes ±π between 0 and 1
    tq, q = resample(t, p, [-0.5, 0.5, 1.5, 2.0, 2.5])
    assert list(tq) == [0.5, 1.5, 2.0]
    np.testing.assert_allclose(q[0, :2], [0.5, 1.0])
    assert math.cos(q[0, 2]) == pytest.approx(-1.0, abs=1e-3)  # through π, not through 0


def test_the_ate_of_two_written_trajectories_is_the_metric(tmp_path):
    """Read back and associated by time stamp, the files give the ATE the run computed."""
    rng = np.random.default_rng(0)
    t_true = np.arange(0, 20, 0.05)
    true = np.column_stack([t_true, np.sin(t_true), np.zeros_like(t_true)])
    t_est = np.arange(0, 20.002, 0.004)
    est = np.column_stack([t_est, np.sin(t_est) + rng.normal(0, 0.01, len(t_est)), np.zeros_like(t_est)])
    ate = localisation_metrics(true, est, t_true=t_true, t_est=t_est)["ate_rmse_m"]
    ts, at = resample(t_est, est, t_true)
    (tmp_path / "true.tum").write_text(tum_text(t_true, true))
    (tmp_path / "est.tum").write_text(tum_text(ts, at))
    a_t, a = read_tum(tmp_path / "true.tum")
    b_t, b = read_tum(tmp_path / "est.tum")
    j = np.searchsorted(b_t, a_t)  # exact stamps: the association evo makes (nearest within 10 ms)
    assert np.abs(b_t[j] - a_t).max() < 1e-9
    assert math.sqrt(np.mean(np.sum((a[:, :2] - b[j, :2]) ** 2, axis=1))) == pytest.approx(ate, abs=2e-6)
