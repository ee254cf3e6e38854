"""spr eval perception / ipm-pitch on a tiny held-out lot, and the camera-model check: ground
points seen by MuJoCo's own (depth) camera land where IPM says within 1 cm up to 8 m."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from perception.camera import depth_to_points, pixel_to_ground, project_points
from perception.geometry import CameraIntrinsics, Mount
from perception.types import Footprint, LineSegment, SegClass
from sim.world.lot import LotConfig


def tiny_lot(rng):
    return LotConfig(rows=2, spots_per_row=4, buildings=0, trees=False, fences=False, occupancy=0.3)


@pytest.fixture(scope="module")
def frames():
    from sim.eval.frames import EvalSpec, render_frames

    return list(render_frames(EvalSpec(frames=2, frames_per_lot=2, seed=1, lot_params=tiny_lot)))


@pytest.fixture(scope="module")
def result(frames):
    from sim.eval.frames import EvalSpec
    from sim.eval.perception import evaluate

    return evaluate(EvalSpec(frames=2, frames_per_lot=2, seed=1, lot_params=tiny_lot), frames=frames)


def test_eval_returns_sane_numbers(result):
    assert result["frames"] == 2
    seg = result["segmenters"]
    assert seg["classical"]["status"] == "ok"
    assert seg["cnn"]["status"] == "ok" or seg["cnn"]["status"].startswith("model missing")
    for name, s in seg.items():
        if s["status"] != "ok":
            continue
        for c, v in s["iou"].items():
            assert v is None or 0.0 <= v <= 1.0, (name, c, v)
        lines = s["lines"]
        assert lines["recall"] is None or 0.0 <= lines["recall"] <= 1.0
        assert lines["precision"] is None or 0.0 <= lines["precision"] <= 1.0
        assert s["latency_ms"]["total"]["median"] > 0.0
        assert s["latency_ms"]["total"]["n"] == 2
    # perfect segmentation scores 1, and the classical baseline finds paint on default appearance
    assert seg["oracle"]["iou"]["marking"] == 1.0
    assert seg["classical"]["iou"]["marking"] > 0.3
    assert seg["classical"]["iou"]["ground"] > 0.6


def test_tables_print(result, capsys):
    from sim.commands.eval_perception import print_perception

    print_perception(result)
    out = capsys.readouterr().out
    assert "segmentation IoU" in out and "classical" in out and "latency" in out


def test_frames_are_held_out_and_deterministic(frames):
    from sim.eval.frames import HELD_OUT_SEED_LO, EvalSpec, render_frames

    a = frames[0]
    b = next(render_frames(EvalSpec(frames=1, frames_per_lot=2, seed=1, lot_params=tiny_lot)))
    assert np.array_equal(a.image, b.image) and a.pose == b.pose
    assert a.lot_seed >= HELD_OUT_SEED_LO >= 2**31 - 1  # sim.learn.dataset draws lot seeds in [0, 2**31 - 1)


def test_endpoint_errors_and_footprint_matching():
    from sim.eval.perception import _VehicleScore, endpoint_errors, match_footprints

    gt = [np.array([[0.0, 0.0], [4.0, 0.0]])]
    lines = [LineSegment((0.03, 0.02), (3.96, 0.0)), LineSegment((0.0, 3.0), (4.0, 3.0))]
    errs, inner = endpoint_errors(gt, lines)
    assert len(errs) == 2  # the far line is not matched
    assert errs == pytest.approx([math.hypot(0.03, 0.02), 0.04]) and inner == errs
    errs, inner = endpoint_errors(gt, lines, np.array([[0.0, 0.0], [3.9, 0.0]]), lambda xy: xy[:, 0] < 2.0)
    assert errs == pytest.approx([math.hypot(0.03, 0.02), 0.06]) and inner == pytest.approx(errs[:1])
    g = [Footprint((5.0, 0.0), 4.5, 1.8, 0.0), Footprint((5.0, 3.0), 4.5, 1.8, 0.0)]
    d = [
        Footprint((5.1, 3.0), 4.4, 1.9, math.pi + 0.05),
        Footprint((5.0, 0.2), 4.5, 1.8, 0.1),
        Footprint((20, 0), 4, 2, 0),
    ]
    pairs = match_footprints(g, d, 2.0)
    assert {(id(a), id(b)) for a, b in pairs} == {(id(g[0]), id(d[1])), (id(g[1]), id(d[0]))}
    sc = _VehicleScore()
    sc.add(g, g, d, 2.0)
    r = sc.result()
    assert r["matched"] == 2 and r["unmatched_detections"] == 1
    assert r["heading_error_deg"]["p95"] < 6.0  # 180° flips are no error


def test_cli_json_parses(monkeypatch):
    from typer.testing import CliRunner

    import sim.eval.frames as frames
    from sim.cli import app

    orig = frames.EvalSpec
    monkeypatch.setattr(frames, "EvalSpec", lambda **kw: orig(**kw, lot_params=tiny_lot))
    res = CliRunner().invoke(app, ["eval", "perception", "--frames", "1", "--json", "--seed", "1"])
    assert res.exit_code == 0, res.output
    r = json.loads(res.stdout)
    assert r["frames"] == 1 and "classical" in r["segmenters"]
    bad = CliRunner().invoke(app, ["eval", "perception", "--appearance", "foggy"])
    assert bad.exit_code != 0


def test_pitch_error_analytic_matches_closed_form_and_grows():
    from sim.eval.ipm_pitch import pitch_error_analytic, pitch_error_closed_form

    intr = CameraIntrinsics.from_fov(640, 480, 90.0)
    mount = Mount(0.5, 0.26, 1.0, 0.0, math.radians(28.0), math.radians(90.0))
    d = [1.0, 2.0, 4.0, 8.0]
    for o in (-2.0, 1.0, 3.0):
        a = pitch_error_analytic(mount, intr, o, d)
        assert a == pytest.approx(pitch_error_closed_form(1.0, o, d), rel=1e-6, abs=1e-9)
        assert np.all(np.diff(a) > 0)
    assert np.allclose(pitch_error_analytic(mount, intr, 0.0, d), 0.0, atol=1e-9)


def test_ipm_pitch_rendered_agrees_with_the_camera_model(frames):
    import sim.eval.ipm_pitch as ev

    r = ev.ipm_pitch(ev.PitchSpec(offsets_deg=(0.0, 2.0), frames=2, seed=1, segmenter="gt"), frames=frames)
    zero, two = r["rendered"]["+0.0"], r["rendered"]["+2.0"]
    pairs = [(m, a) for m, a in zip(two["median"], two["analytic_same_points"]) if m is not None]
    assert pairs, "no GT endpoint matched"
    for m, a in pairs:
        assert abs(m - a) < 0.1 + 0.2 * a
    from sim.commands.eval_perception import print_pitch

    print_pitch(r, None)
    near = [v for v, d in zip(zero["median"], r["mean_distance_m"]) if v is not None and d < 4.0]
    assert near and max(near) < 0.05  # the true mount: centimetres near the camera


def test_mujoco_camera_ground_points_land_where_ipm_says_within_1cm_up_to_8m():
    """Depth rendered by MuJoCo's own camera -> 3D points with the config mount; for asphalt pixels they
    must lie on the ground where ``pixel_to_ground`` puts them (a mount/frustum mismatch of 0.1° already
    moves a point 8 m away by ~1.5 cm)."""
    import mujoco

    from robot.config import CameraConfig, MountConfig, RobotConfig
    from sim.eval.frames import eval_cameras
    from sim.sensors.camera import CameraSensor
    from sim.world.appearance import AppearanceConfig, resolve_appearance
    from sim.world.lot import generate_lot
    from sim.world.mjcf import world_spec

    cams = eval_cameras() + (
        CameraConfig(name="front", mount=MountConfig(x=0.95, y=0.0, z=1.0, pitch_deg=30.0)),
        CameraConfig(
            name="tilted",
            width=320,
            height=240,
            hfov_deg=70.0,
            mount=MountConfig(x=0.3, y=0.1, z=0.8, roll_deg=4.0, pitch_deg=20.0, yaw_deg=30.0),
        ),
    )
    base = RobotConfig()
    cfg = base.model_copy(update={"sensors": base.sensors.model_copy(update={"cameras": cams})})
    rng = np.random.default_rng(0)
    lot = generate_lot(LotConfig(rows=1, spots_per_row=3, occupancy=0.0, buildings=0, lamp_posts=False), rng)
    app = resolve_appearance(AppearanceConfig(preset="default"), lot, rng)
    model = world_spec(lot, app, cfg).compile()
    data = mujoco.MjData(model)
    qa = int(model.jnt_qposadr[model.joint("spr/root").id])
    s = lot.start
    data.qpos[qa : qa + 2] = (s.x, s.y)
    data.qpos[qa + 3 : qa + 7] = (math.cos(s.yaw / 2), 0.0, 0.0, math.sin(s.yaw / 2))
    mujoco.mj_forward(model, data)
    chassis = data.body("spr/chassis")
    assert abs(chassis.xpos[2]) < 1e-3 and chassis.xmat[8] > 1 - 1e-9  # base_link on the ground, level
    for c in cams:
        cam = CameraSensor(model, c, np.random.default_rng(1))
        try:
            depth = cam.render_depth(data).astype(np.float64)
            lab = cam.label_image(model, data).to_seg_classes()
        finally:
            cam.close()
        intr, mount = cam.intrinsics, cam.mount
        vs, us = np.nonzero(lab == SegClass.GROUND)
        uv = np.c_[us, vs].astype(float)
        ipm = pixel_to_ground(uv, intr, mount)
        rng_m = np.hypot(ipm[:, 0] - mount.x, ipm[:, 1] - mount.y)
        keep = np.isfinite(rng_m) & (rng_m <= 8.0)
        assert keep.sum() > 2000, c.name
        d = np.zeros_like(depth)
        d[vs[keep], us[keep]] = depth[vs[keep], us[keep]]
        pts = depth_to_points(d, intr, mount)  # row-major order = np.nonzero order
        err = np.linalg.norm(pts[:, :2] - ipm[keep], axis=1)
        assert np.abs(pts[:, 2]).max() < 0.01, c.name
        assert err.max() < 0.01, f"{c.name}: {err.max():.4f} m"
        far = rng_m[keep] > 7.0
        assert far.sum() > 20, c.name  # the check reaches 8 m
        # and back: the IPM points project onto the pixels they came from
        back = project_points(np.c_[ipm[keep], np.zeros(keep.sum())], intr, mount)
        assert np.abs(back - uv[keep]).max() < 0.1
