"""Training loop, ONNX export with the fixed I/O, metrics and model card (skipped without torch)."""

import json

import cv2
import numpy as np
import pytest

from perception.types import SegClass
from sim.train_seg import confusion, iou_from_confusion


def test_iou_from_confusion():
    gt = np.array([0, 0, 1, 1, 2, 2])
    pr = np.array([0, 1, 1, 1, 2, 0])
    iou = iou_from_confusion(confusion(pr, gt))
    assert iou["GROUND"] == pytest.approx(1 / 3)
    assert iou["MARKING"] == pytest.approx(2 / 3)
    assert iou["VEHICLE"] == pytest.approx(1 / 2)
    assert np.isnan(iou["OTHER"])


def _fake_dataset(folder, n=6, w=64, h=48, seed=0):
    rng = np.random.default_rng(seed)
    (folder / "images").mkdir(parents=True)
    (folder / "labels").mkdir()
    frames = []
    for k in range(n):
        img = np.full((h, w, 3), 70, np.uint8)
        lab = np.zeros((h, w), np.uint8)
        x = int(rng.integers(5, w - 10))
        img[:, x : x + 4] = 230
        lab[:, x : x + 4] = SegClass.MARKING
        name = f"{k:05d}.png"
        cv2.imwrite(str(folder / "images" / name), img)
        cv2.imwrite(str(folder / "labels" / name), lab)
        frames.append({"image": f"images/{name}", "label": f"labels/{name}", "appearance": "default"})
    (folder / "meta.json").write_text(json.dumps({"frames": frames}))
    return folder


def test_train_exports_a_model_with_the_fixed_io(tmp_path):
    pytest.importorskip("torch")
    from perception.cnn import OnnxSegmenter
    from sim.train_seg import TrainConfig, evaluate_onnx, train, write_model_card

    data = _fake_dataset(tmp_path / "d")
    out = tmp_path / "m.onnx"
    cfg = TrainConfig(crop=(64, 48), batch=4, max_steps=60, lr=1e-2, budget_s=600.0, val_fraction=0.2)
    summary = train(data, out, cfg, log=lambda *_: None)
    assert summary["steps"] == 60 and 30_000 < summary["params"] < 150_000
    seg = OnnxSegmenter(out)
    assert seg.size == (64, 48)
    ev = evaluate_onnx(out, data)
    assert ev["iou"]["MARKING"] > 0.5  # it learned the stripe, not just the background
    summary["onnx"] = str(out)
    card = tmp_path / "MODEL_CARD.md"
    write_model_card(card, summary, {"fake": ev})
    text = card.read_text()
    assert '`[1, 3, 48, 64]`' in text and "| fake |" in text
