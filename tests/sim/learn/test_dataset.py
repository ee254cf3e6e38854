"""spr dataset: rendered RGB + label pairs, label downsampling, plate boxes, determinism."""

import json

import numpy as np
import pytest

from perception.types import SegClass
from sim.learn.dataset import DatasetSpec, _poses, downsample_labels, generate, plate_boxes, random_lot_params


def test_downsample_labels_is_a_majority_with_marking_ties():
    lab = np.zeros((4, 4), np.uint8)
    lab[0, 0:2] = SegClass.MARKING  # 2 of 4 in the top-left block: tie -> MARKING
    lab[2:4, 2:4] = SegClass.VEHICLE
    lab[3, 3] = SegClass.OTHER  # 3 of 4 vehicle -> VEHICLE
    small = downsample_labels(lab, (2, 2))
    assert small.tolist() == [[SegClass.MARKING, SegClass.GROUND], [SegClass.GROUND, SegClass.VEHICLE]]
    assert downsample_labels(lab, (4, 4)).tolist() == lab.tolist()


def test_plate_boxes_from_segmentation_render():
    seg = np.full((10, 20, 2), -1, np.int32)
    seg[2:5, 3:9] = (7, 5)  # geom 7
    seg[6, 10] = (7, 1)  # same id but not a geom: ignored
    seg[8:10, 15:20] = (9, 5)
    assert plate_boxes(seg, np.array([7, 9, 11])) == [(3, 2, 6, 3), (15, 8, 5, 2)]


def test_spec_is_validated():
    with pytest.raises(ValueError, match="appearance"):
        DatasetSpec(frames=1, appearance="night")
    with pytest.raises(ValueError):
        DatasetSpec(frames=0)
    with pytest.raises(ValueError, match="cameras"):
        DatasetSpec(frames=1, cameras="rear")


def test_random_lots_and_poses_are_clear_of_vehicles():
    from sim.world.lot import generate_lot

    rng = np.random.default_rng(0)
    lot = generate_lot(random_lot_params(rng), rng)
    poses = _poses(lot, 30, rng)
    assert len(poses) == 30
    for x, y, _ in poses:
        for v in lot.vehicles:
            d = np.array([x, y]) - v.center
            c, s = np.cos(v.yaw), np.sin(v.yaw)
            inside = abs(c * d[0] + s * d[1]) < v.length / 2 and abs(-s * d[0] + c * d[1]) < v.width / 2
            assert not inside


def test_generate_writes_pairs_and_is_deterministic(tmp_path):
    spec = DatasetSpec(frames=2, appearance="default", size=(160, 120), seed=4, frames_per_lot=2)
    meta = generate(spec, tmp_path / "a")
    import cv2

    assert meta["complete"] and len(meta["frames"]) == 2
    on_disk = json.loads((tmp_path / "a" / "meta.json").read_text())
    assert on_disk["frames"] == meta["frames"]
    for f in meta["frames"]:
        img = cv2.imread(str(tmp_path / "a" / f["image"]), cv2.IMREAD_COLOR)
        lab = cv2.imread(str(tmp_path / "a" / f["label"]), cv2.IMREAD_UNCHANGED)
        assert img.shape == (120, 160, 3) and lab.shape == (120, 160) and lab.dtype == np.uint8
        assert set(np.unique(lab)) <= {int(c) for c in SegClass}
        assert (lab == SegClass.GROUND).mean() > 0.2  # the robot stands on the lot and sees the ground
    share = meta["class_share"]
    assert abs(sum(share.values()) - 1.0) < 1e-6
    with pytest.raises(FileExistsError):
        generate(spec, tmp_path / "a")
    meta_b = generate(spec, tmp_path / "b")
    assert [f["pose"] for f in meta_b["frames"]] == [f["pose"] for f in meta["frames"]]
    for f in meta["frames"]:
        a = cv2.imread(str(tmp_path / "a" / f["label"]), cv2.IMREAD_UNCHANGED)
        b = cv2.imread(str(tmp_path / "b" / f["label"]), cv2.IMREAD_UNCHANGED)
        assert np.array_equal(a, b)


def test_patrol_cameras_render_the_side_pair_at_each_pose(tmp_path):
    spec = DatasetSpec(
        frames=2, appearance="hard", size=(160, 120), seed=5, frames_per_lot=2, cameras="patrol"
    )
    meta = generate(spec, tmp_path / "p")
    assert [f["camera"] for f in meta["frames"]] == ["left", "right"]
    assert meta["frames"][0]["pose"] == meta["frames"][1]["pose"]
    assert meta["cameras"] == ["left", "right"] and meta["spec"]["cameras"] == "patrol"
    import cv2

    a, b = (cv2.imread(str(tmp_path / "p" / f["image"])) for f in meta["frames"])
    assert a.shape == (120, 160, 3) and not np.array_equal(a, b)  # two different views


def test_poses_head_along_the_route_unless_turned():
    from sim.world.lot import generate_lot

    rng = np.random.default_rng(3)
    lot = generate_lot(random_lot_params(rng), rng)
    route = np.asarray(lot.route, float)

    def off_route(poses):  # |yaw - route direction at the nearest route point| [rad], sign-free
        out = []
        for x, y, yaw in poses:
            k = int(np.argmin(np.hypot(route[:, 0] - x, route[:, 1] - y)))
            t = route[(k + 1) % len(route)] - route[k - 1]
            out.append(abs(np.angle(np.exp(1j * (yaw - np.arctan2(t[1], t[0]))))))
        return np.array(out)

    along = off_route(_poses(lot, 40, rng, turn_prob=0.0, random_prob=0.0))
    turned = off_route(_poses(lot, 40, rng, turn_prob=1.0, random_prob=0.0))
    assert np.mean(along < 0.8) > 0.85
    assert np.mean(np.abs(turned - np.pi / 2) < 0.8) > 0.85


def test_random_views_render_side_perspective_top_and_avm_frames(tmp_path):
    from sim.learn.dataset import IGNORE

    spec = DatasetSpec(frames=10, appearance="random", size=None, seed=2, frames_per_lot=10, cameras="random")
    meta = generate(spec, tmp_path / "r")
    import cv2

    views = [f["view"] for f in meta["frames"]]
    assert len(views) == 10 and set(views) <= {"patrol", "perspective", "top", "avm"} and len(set(views)) >= 3
    for f in meta["frames"]:
        lab = cv2.imread(str(tmp_path / "r" / f["label"]), cv2.IMREAD_UNCHANGED)
        img = cv2.imread(str(tmp_path / "r" / f["image"]))
        assert img.shape[:2] == lab.shape and lab.shape[0] % 32 == 0 and lab.shape[1] % 32 == 0
        assert set(np.unique(lab)) <= {*range(len(SegClass)), IGNORE}
        if f["view"] == "avm":  # the car box in the middle is black and ignored
            h, w = lab.shape
            assert lab[h // 2, w // 2] == IGNORE and img[h // 2, w // 2].max() < 40  # (noise, JPEG)
            assert (lab == SegClass.GROUND).mean() > 0.2
    assert abs(sum(meta["class_share"].values()) - 1.0) < 1e-6


def test_avm_compositor_takes_each_sector_from_its_camera():
    from perception.geometry import CameraIntrinsics
    from sim.learn.dataset import IGNORE, AvmCompositor, avm_rig

    rig = avm_rig(np.random.default_rng(7))
    intr = CameraIntrinsics.from_fov(160, 120, 150.0)
    comp = AvmCompositor(rig, intr)
    imgs = [np.full((120, 160, 3), 40 * (k + 1), np.uint8) for k in range(4)]
    labs = [np.full((120, 160), k, np.uint8) for k in range(4)]
    rgb, lab = comp.compose(imgs, labs, [1.0] * 4)
    if rig.turn:
        rgb, lab = np.rot90(rgb, -1), np.rot90(lab, -1)
    rows, cols = rig.bev.shape
    assert lab.shape == (rows, cols)
    assert lab[rows // 2, cols // 2] == IGNORE and rgb[rows // 2, cols // 2].max() == 0  # the car
    assert lab[2, cols // 2] == 0 and rgb[2, cols // 2, 0] == 40  # ahead: the front camera
    assert lab[rows - 3, cols // 2] == 1  # behind: the rear camera
    assert lab[rows // 2, 2] == 2 and lab[rows // 2, cols - 3] == 3  # left, right
