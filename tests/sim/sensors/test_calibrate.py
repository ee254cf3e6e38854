"""``spr calibrate sensors``: noise fitted from a log whose noise is known, written as sections the twin
reads; the Husky profile shipped in scenarios/husky_noise.toml is what the Husky log gives."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from robot.config import RobotConfig, validate
from sim.sensors.calibrate import calibrate, noise_toml, twin_rate
from tests.realdata import HUSKY_BAG, real_data_folder
from tests.sim.synthetic_log import write_log

ROOT = Path(__file__).resolve().parents[3]


@pytest.fixture(scope="module")
def fit(tmp_path_factory):
    log, config, _ = write_log(
        tmp_path_factory.mktemp("cal"),
        np.random.default_rng(5),
        gyro_std=0.003,
        gyro_bias=0.002,
        speed_scale=1.03,
        gnss_std=0.3,
    )
    return calibrate(config, log)


def test_the_fit_recovers_the_noise_the_log_was_made_with(fit):
    g, o, n = fit["gyro"], fit["odometry"], fit["gnss"]
    assert len(g["still_segments"]) == 3 and g["rate_hz"] == pytest.approx(50.0)
    assert g["noise_std"] == pytest.approx(0.003, rel=0.1)
    assert g["noise_density"] == pytest.approx(0.003 / np.sqrt(50.0), rel=0.1)
    assert g["bias"] == pytest.approx(0.002, abs=2e-4)
    assert g["bias_walk"] < 1e-3  # a constant bias: no walk beyond the noise of the segments' means
    assert o["speed_scale"] == pytest.approx(1.03, abs=0.01)
    assert o["turn_scale"] == pytest.approx(1.0, abs=0.05)  # the bicycle model's yaw rate is the truth
    assert n["noise_std"] == pytest.approx(0.3, rel=0.3) and n["outages"] == 0
    assert n["rate_hz"] == pytest.approx(5.0)


def test_the_sections_are_what_the_twin_reads(fit):
    text = noise_toml(fit)
    data = tomllib.loads(text)
    cfg = validate(RobotConfig, data["robot"])
    assert cfg.sensors.imu.gyro_noise_std == pytest.approx(fit["gyro"]["noise_std"], rel=1e-2)
    assert cfg.sensors.encoders.speed_scale == pytest.approx(fit["odometry"]["speed_scale"], rel=1e-3)
    assert cfg.sensors.gnss.noise_std == pytest.approx(fit["gnss"]["noise_std"], rel=1e-2)
    assert "# odom_speed_scale = " in text and "# gyro_bias0 = " in text
    assert twin_rate(30.0116) == pytest.approx(1000.0 / 33) and twin_rate(2.5005) == 2.5
    from sim.timing import substeps

    assert substeps(1.0 / cfg.sensors.imu.rate_hz, 0.001) == 20  # a period the twin can run


@pytest.mark.slow
@pytest.mark.skipif(not (real_data_folder() / HUSKY_BAG).exists(), reason="real data not found")
def test_the_shipped_husky_profile_is_what_the_husky_log_gives():
    fit = calibrate(ROOT / "robot" / "examples" / "husky_replay.toml", real_data_folder() / HUSKY_BAG, 0.5)
    fitted = tomllib.loads(noise_toml(fit))["robot"]["sensors"]
    shipped = tomllib.loads((ROOT / "scenarios" / "husky_noise.toml").read_text())["robot"]["sensors"]
    for section, values in fitted.items():
        for key, value in values.items():
            assert shipped[section][key] == pytest.approx(value, rel=1e-3), (section, key)
