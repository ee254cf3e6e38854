"""``spr eval localisation``: the estimate against the log's own GNSS fixes, held out from it."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from sim.eval.localisation import evaluate_log, rigid_fit_2d
from tests.realdata import HUSKY_BAG, JACKAL_BAG, XSENS_BAG, real_data_folder
from tests.sim.synthetic_log import write_log

REAL = real_data_folder()
EXAMPLES = __import__("pathlib").Path(__file__).resolve().parents[3] / "robot" / "examples"


def test_rigid_fit_recovers_a_rotation_translation_and_scale():
    rng = np.random.default_rng(0)
    a = rng.uniform(-20, 20, (50, 2))
    th = 0.8
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    b = 1.1 * a @ R.T + (3.0, -4.0)
    R1, t1, s1 = rigid_fit_2d(a, b, scale=True)
    np.testing.assert_allclose(R1, R, atol=1e-9)
    np.testing.assert_allclose(t1, (3.0, -4.0), atol=1e-9)
    assert s1 == pytest.approx(1.1)
    R2, _, s2 = rigid_fit_2d(a, a @ R.T)
    np.testing.assert_allclose(R2, R, atol=1e-9)
    assert s2 == 1.0


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    return write_log(tmp_path_factory.mktemp("syn"), np.random.default_rng(1))


def test_a_log_with_known_truth_scores_as_its_noise_says(synthetic):
    """GNSS with 0.3 m white noise per axis (0.42 m RMS in 2D): fused, the estimate is about that far
    from the held-out fixes; withheld, the bias-learning dead reckoning drifts a few decimetres over
    150 m; the path is the odometry's."""
    log, config, truth = synthetic
    result, arrays = evaluate_log(config, log, holdout_every=5)
    w, h = result["gnss_withheld"], result["held_out"]
    assert result["fixes"] == 600 and h["fused"] == 480 and h["n"] == 120
    assert 0.35 < h["rms_m"] < 0.5
    assert w["rigid_fit"]["rms_m"] < 1.0 and w["rigid_fit"]["n"] == 600
    assert w["path_over_odometry"] == pytest.approx(1.0, abs=0.01)
    assert w["odometry_distance_m"] == pytest.approx(truth.distance, rel=0.01)
    fit = arrays["fitted"]
    err = np.hypot(*(fit[-1, 1:3] - truth.pose[-1, :2]))
    assert err < 1.5  # the fitted dead reckoning ends where the robot did
    loc = result["localisation_gnss_withheld"]
    assert "gnss" not in loc["readings"] and loc["ekf"]["bias standstill"] > 0


def test_the_command_writes_its_files_and_one_json_object(tmp_path):
    from sim.cli import app

    log, config, _ = write_log(tmp_path, np.random.default_rng(2), duration=30.0, stops=((0.0, 6.0),))
    res = CliRunner().invoke(
        app,
        ["eval", "localisation", "--config", str(config), "--log", str(log), "--json", "--quiet"]
        + ["--out", str(tmp_path / "ev"), "--holdout-every", "4"],
    )
    assert res.exit_code == 0, res.output
    obj = json.loads(res.stdout.strip().splitlines()[-1])
    assert obj["holdout_every"] == 4 and obj["held_out"]["n"] == 37
    assert (tmp_path / "ev" / "localisation.png").stat().st_size > 10_000
    assert json.loads((tmp_path / "ev" / "localisation.json").read_text())["fixes"] == 150


@pytest.mark.slow
@pytest.mark.skipif(not (REAL / HUSKY_BAG).exists(), reason=f"real data not found at {REAL}")
def test_husky_log_gnss_withheld_and_held_out():
    """The shipped robot/examples/husky_replay.toml on the Husky log: all fixes withheld, the dead
    reckoning fits the fixes within 2.5 m RMS; every 5th held out, the estimate is within 1.5 m RMS of
    them; no fix is left rejected for good."""
    result, _ = evaluate_log(EXAMPLES / "husky_replay.toml", REAL / HUSKY_BAG, holdout_every=5)
    assert result["gnss_withheld"]["rigid_fit"]["rms_m"] <= 2.5
    assert result["held_out"]["rms_m"] <= 1.5
    ekf = result["localisation_held_out"]["ekf"]
    assert ekf["gnss fused"] > 0.9 * result["held_out"]["fused"]


@pytest.mark.slow
@pytest.mark.skipif(not (REAL / XSENS_BAG).exists(), reason=f"real data not found at {REAL}")
def test_xsens_and_jackal_logs_path_length_and_end_pose():
    xs, _ = evaluate_log(EXAMPLES / "xsens_replay.toml", REAL / XSENS_BAG)
    w = xs["gnss_withheld"]
    assert xs["held_out"] is None and w["rigid_fit"] is None  # no GNSS in this log
    assert w["path_over_odometry"] == pytest.approx(1.0, abs=0.05)
    assert w["odometry_distance_m"] > 450.0  # the twist read in the odometry's frame (|v| ≈ 4 m/s)
    ja, _ = evaluate_log(EXAMPLES / "jackal_replay.toml", REAL / JACKAL_BAG)
    end = ja["gnss_withheld"]["end_pose"]
    assert end["t"] > 108.0 and np.isfinite([end["x"], end["y"], end["yaw_deg"]]).all()
    assert ja["gnss_withheld"]["path_over_odometry"] == pytest.approx(1.0, abs=0.05)
