"""Training loop, ONNX export with the fixed I/O, metrics and model card (skipped without torch)."""

import json

import cv2
import numpy as np
import pytest

from perception.types import SegClass
from sim.eval.metrics import class_iou, confusion_matrix


def test_class_iou_from_the_confusion_matrix():
    gt = np.array([0, 0, 1, 1, 2, 2])
    pr = np.array([0, 1, 1, 1, 2, 0])
    iou = class_iou(confusion_matrix(pr, gt))
    assert iou["ground"] == pytest.approx(1 / 3)
    assert iou["marking"] == pytest.approx(2 / 3)
    assert iou["vehicle"] == pytest.approx(1 / 2)
    assert iou["other"] is None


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


@pytest.mark.slow
def test_train_exports_a_model_with_the_fixed_io(tmp_path):
    pytest.importorskip("torch")
    from perception.cnn import OnnxSegmenter
    from sim.learn.export import evaluate_onnx, write_model_card
    from sim.learn.train import TrainConfig, train

    data = _fake_dataset(tmp_path / "d")
    out = tmp_path / "m.onnx"
    cfg = TrainConfig(crop=(64, 48), batch=4, max_steps=60, lr=1e-2, budget_s=600.0, val_fraction=0.2)
    summary = train(data, out, cfg, log=lambda *_: None)
    assert summary["steps"] == 60 and 30_000 < summary["params"] < 150_000
    seg = OnnxSegmenter(out)
    assert seg.size == (64, 48)
    ev = evaluate_onnx(out, data)
    assert ev["iou"]["marking"] > 0.5  # it learned the stripe, not just the background
    summary["onnx"] = str(out)
    card = tmp_path / "MODEL_CARD.md"
    write_model_card(card, summary, {"fake": ev})
    text = card.read_text()
    assert "`[1, 3, 48, 64]`" in text and "| fake |" in text


def test_v2_starts_as_the_v1_model_on_the_pooled_image(tmp_path):
    torch = pytest.importorskip("torch")
    from perception.cnn import OnnxSegmenter
    from sim.learn.export import export_onnx
    from sim.learn.nets import build_model, load_v1_weights

    torch.manual_seed(0)
    v1 = build_model(refine=0)
    with torch.no_grad():  # non-trivial batch-norm statistics, so the fused export differs from identity
        for m in v1.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.2, 0.2)
                m.running_var.uniform_(0.5, 2.0)
    export_onnx(v1, tmp_path / "v1.onnx", (32, 24))
    v2 = build_model(refine=8).eval()
    load_v1_weights(v2, tmp_path / "v1.onnx")
    x = torch.rand(1, 3, 48, 64)
    with torch.no_grad():
        ref = v1.eval()(torch.nn.functional.avg_pool2d(x, 2)).repeat_interleave(2, 2).repeat_interleave(2, 3)
        got = v2(x)
    assert got.shape == (1, 4, 48, 64)
    assert torch.allclose(got, ref, atol=1e-4)
    export_onnx(v2, tmp_path / "v2.onnx", (64, 48))
    assert OnnxSegmenter(tmp_path / "v2.onnx").size == (64, 48)
    with pytest.raises(ValueError, match="convs"):
        load_v1_weights(build_model(channels=(8, 16, 32, 48), refine=8).e1, tmp_path / "v1.onnx")


@pytest.mark.parametrize("arch, size", [("fast", (64, 48)), ("quarter", (64, 64))])
def test_fast_family_trains_exports_and_continues_from_its_own_file(tmp_path, arch, size):
    torch = pytest.importorskip("torch")
    from perception.cnn import OnnxSegmenter
    from sim.learn.export import evaluate_onnx, export_onnx
    from sim.learn.nets import build_fast_model, build_model, build_quarter_model, load_onnx_weights
    from sim.learn.train import TrainConfig, train

    data = _fake_dataset(tmp_path / "d", w=size[0], h=size[1])  # quarter: H, W multiples of 32
    out = tmp_path / f"{arch}.onnx"
    cfg = TrainConfig(crop=size, batch=4, max_steps=80, lr=1e-2, budget_s=600.0, val_fraction=0.2, arch=arch)
    summary = train(data, out, cfg, log=lambda *_: None)
    assert summary["steps"] == 80 and 30_000 < summary["params"] < 100_000
    assert OnnxSegmenter(out).size == size
    assert evaluate_onnx(out, data)["iou"]["marking"] > 0.5
    # the exported file restores the same network (what --init does to continue training) ...
    again = {"fast": build_fast_model, "quarter": build_quarter_model}[arch]().eval()
    assert load_onnx_weights(again, out)
    other = {"fast": build_quarter_model, "quarter": build_fast_model}[arch]()
    assert not load_onnx_weights(other, out)
    x = torch.rand(1, 3, size[1], size[0])
    with torch.no_grad():
        got = again(x).numpy()[0]
    ref = OnnxSegmenter(out)._sess.run(["logits"], {"image": x.numpy()})[0][0]
    assert np.allclose(got, ref, atol=1e-4)
    # ... and refuses another architecture's file
    assert not load_onnx_weights(build_model(), out)
    with pytest.raises(ValueError, match="arch"):
        TrainConfig(arch="resnet")
    export_onnx(build_model(), tmp_path / "v2.onnx", (64, 48))
    with pytest.raises(ValueError, match=f"not a {arch} model"):
        train(
            data,
            tmp_path / "x.onnx",
            TrainConfig(crop=size, max_steps=1, arch=arch, init=str(tmp_path / "v2.onnx")),
            log=lambda *_: None,
        )


def test_the_cli_takes_the_training_configs_defaults(tmp_path, monkeypatch):
    """``spr train seg`` passes on only the options given: the rest are TrainConfig's."""
    pytest.importorskip("torch")
    from typer.testing import CliRunner

    from sim.cli import app
    from sim.learn import train

    seen = []

    def fake_train(data, out, cfg, progress=None, log=None):
        seen.append(cfg)
        raise SystemExit(3)

    monkeypatch.setattr(train, "train", fake_train)
    (tmp_path / "meta.json").write_text("{}")
    args = ["train", "seg", "--data", str(tmp_path), "--out", str(tmp_path / "m.onnx")]
    assert CliRunner().invoke(app, args).exit_code == 3
    assert seen[-1] == train.TrainConfig() and seen[-1].crop == (256, 192)
    more = ["--crop", "64x48", "--arch", "fast", "--minutes", "2", "--steps", "7"]
    assert CliRunner().invoke(app, [*args, *more]).exit_code == 3
    assert seen[-1] == train.TrainConfig(crop=(64, 48), arch="fast", budget_s=120.0, max_steps=7)
