"""``spr eval images``: label conventions, pairing, scores (exact and within a tolerance), overlays, the
command."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from perception.types import SegClass
from sim.eval.images import (
    IGNORE,
    Score,
    colourise,
    decode_label,
    evaluate_images,
    load_folder,
    overlay,
    shares,
)


def _bgr(rgb):
    return np.ascontiguousarray(np.asarray(rgb, np.uint8)[..., ::-1])


def test_colour_labels_decode_to_classes_with_jpeg_tolerance_and_ignore():
    rgb = np.array([[[255, 255, 255], [0, 0, 255], [255, 0, 0], [0, 255, 0], [0, 0, 0], [240, 250, 235]]])
    rgb = np.concatenate([rgb, [[[128, 0, 128]] * 6]], axis=0)  # purple: no class -> ignored
    lab, conv = decode_label(_bgr(rgb))
    assert conv == "colour"
    assert lab[0].tolist() == [SegClass.MARKING, SegClass.GROUND, SegClass.VEHICLE, SegClass.OTHER, IGNORE, 1]
    assert (lab[1] == IGNORE).all()


def test_index_and_line_masks_are_told_apart_and_bad_values_rejected():
    idx = np.array([[0, 1, 2, 3, 255]], np.uint8)
    lab, conv = decode_label(idx)
    assert conv == "index" and lab.tolist() == idx.tolist()
    lines, conv = decode_label(np.array([[0, 255, 255, 0]], np.uint8))
    assert conv == "lines" and lines.tolist() == [[0, 1, 1, 0]]
    with pytest.raises(ValueError, match="class ids"):
        decode_label(np.array([[0, 7]], np.uint8), "x.png")


def test_scores_exact_and_within_the_tolerance():
    label = np.zeros((20, 20), np.uint8)
    label[:, 10] = SegClass.MARKING  # a 1-px line ...
    pred = np.zeros((20, 20), np.uint8)
    pred[:, 12] = SegClass.MARKING  # ... found 2 px off
    pred[0:5, 0:5] = SegClass.VEHICLE
    label[15:20, 15:20] = IGNORE  # ignored pixels count nowhere
    pred[15:20, 15:20] = SegClass.VEHICLE
    sc = Score(tolerance_px=2)
    r = sc.add(pred, label, "index")
    m = r["classes"]["marking"]
    assert m["iou"] == 0.0 and m["precision"] == 0.0 and m["recall"] == 0.0
    assert m["precision_tol"] == pytest.approx(15 / 15) and m["recall_tol"] == pytest.approx(15 / 15)
    assert r["pixels"] == 400 - 25
    v = r["classes"]["vehicle"]
    assert v["label_share"] == 0.0 and v["predicted_share"] == pytest.approx(25 / 375, abs=1e-4)
    tight = Score(tolerance_px=1).add(pred, label, "index")["classes"]["marking"]
    assert tight["precision_tol"] == 0.0
    assert sc.result()["classes"]["marking"] == m  # one image pooled = that image
    lines = Score(1).add(pred, label, "lines")
    assert list(lines["classes"]) == ["marking"]
    assert shares(pred)["vehicle"] == pytest.approx(50 / 400)


def test_overlay_panels_and_colours():
    rgb = np.full((4, 6, 3), 100, np.uint8)
    pred = np.full((4, 6), SegClass.MARKING, np.uint8)
    assert overlay(rgb, pred).shape == (4, 12, 3)
    ov = overlay(rgb, pred, np.full((4, 6), SegClass.VEHICLE, np.uint8), alpha=1.0)
    assert ov.shape == (4, 18, 3)
    assert ov[0, 6].tolist() == [255, 255, 255] and ov[0, 12].tolist() == [255, 0, 0]
    assert colourise(np.array([[IGNORE]], np.uint8)).tolist() == [[[0, 0, 0]]]


def _folder(tmp_path, label_name="a_gt.png"):
    (tmp_path / "im").mkdir()
    (tmp_path / "lb").mkdir()
    img = np.full((32, 48, 3), 70, np.uint8)
    img[:, 20:24] = 240
    cv2.imwrite(str(tmp_path / "im" / "a.jpg"), img)
    cv2.imwrite(str(tmp_path / "im" / "b.png"), img)
    lab = np.zeros((32, 48, 3), np.uint8)
    lab[:] = (255, 0, 0)  # BGR blue: free space
    lab[:, 20:24] = 255
    cv2.imwrite(str(tmp_path / "lb" / label_name), lab)
    return tmp_path / "im", tmp_path / "lb"


def test_folder_pairs_by_stem_and_suffix_and_keeps_unlabelled_images(tmp_path):
    im, lb = _folder(tmp_path)
    items = load_folder(im, lb)
    assert [(i.name, i.convention) for i in items] == [("a", "colour"), ("b", "none")]
    assert items[0].label.shape == (32, 48) and (items[0].label[:, 21] == SegClass.MARKING).all()
    with pytest.raises(ValueError, match="no label"):
        load_folder(im, lb, require_labels=True)
    cv2.imwrite(str(lb / "b.png"), np.zeros((10, 10), np.uint8))
    with pytest.raises(ValueError, match="label is 10x10"):
        load_folder(im, lb)
    with pytest.raises(ValueError, match="not a folder"):
        load_folder(lb.parent / "nothing")
    (lb.parent / "empty").mkdir()
    with pytest.raises(ValueError, match="no images"):
        load_folder(lb.parent / "empty")


def test_a_single_image_pairs_with_a_single_label_whatever_the_names(tmp_path):
    im, lb = _folder(tmp_path, "ground_truth.png")
    (im / "b.png").unlink()
    assert load_folder(im, lb)[0].convention == "colour"


def test_evaluate_images_scores_and_writes_overlays(tmp_path):
    from perception.segmentation import ClassicalSegmenter

    im, lb = _folder(tmp_path)
    r = evaluate_images(load_folder(im, lb), ClassicalSegmenter(), 2, tmp_path / "ov")
    assert r["images"] == 2 and r["labelled"] == 1
    assert r["pooled"]["classes"]["marking"]["recall_tol"] > 0.9
    assert "predicted_share" in r["per_image"][1]
    png = cv2.imread(r["per_image"][0]["overlay"])
    assert png.shape == (32, 48 * 3, 3)
    assert cv2.imread(r["per_image"][1]["overlay"]).shape == (32, 48 * 2, 3)


def _cli(*args):
    from sim.commands import eval_images

    app = typer.Typer()
    ev = typer.Typer()
    app.add_typer(ev, name="eval")

    class Groups:
        eval = ev

    eval_images.register(Groups)
    return CliRunner().invoke(app, ["eval", "images", *args])


def test_command_prints_one_json_object_and_fails_cleanly(tmp_path):
    im, lb = _folder(tmp_path)
    res = _cli("--images", str(im), "--labels", str(lb), "--segmenter", "classical", "--json")
    assert res.exit_code == 0, res.output
    r = json.loads(res.stdout.strip().splitlines()[-1])
    assert r["segmenter"] == "classical" and r["pooled"]["classes"]["marking"]["iou"] > 0.5
    res = _cli("--images", str(im), "--segmenter", "sobel")
    assert res.exit_code == 2 and "sobel" in res.output
    res = _cli("--images", str(tmp_path / "missing"))
    assert res.exit_code == 2 and "not a folder" in res.output
    res = _cli("--images", str(im), "--segmenter", "classical", "--out", str(tmp_path / "ov"))
    assert res.exit_code == 0 and (tmp_path / "ov" / "a_overlay.png").is_file()
