"""OnnxSegmenter on tiny hand-built ONNX graphs (no torch): I/O contract, resizing, load errors."""

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from perception.cnn import OnnxSegmenter
from perception.segmentation import Segmenter
from perception.types import SegClass


def _model(path, h=24, w=32, in_name="image", out_name="logits", out_ch=4, in_type=TensorProto.FLOAT):
    """A 1x1 convolution: MARKING wins on bright pixels, VEHICLE on red-dominant ones, else GROUND."""
    wgt = np.zeros((out_ch, 3, 1, 1), np.float32)
    bias = np.zeros(out_ch, np.float32)
    if out_ch >= 3:
        wgt[1, :, 0, 0] = 10.0  # marking: 10 (r + g + b) - 21 > 0 when mean > 0.7
        bias[1] = -21.0
        wgt[2, :, 0, 0] = (20.0, -20.0, -20.0)  # vehicle: red minus the rest
        bias[2] = -5.0
    nodes = [helper.make_node("Conv", ["x", "W", "B"], [out_name])]
    inits = [numpy_helper.from_array(wgt, "W"), numpy_helper.from_array(bias, "B")]
    if in_type != TensorProto.FLOAT:
        nodes.insert(0, helper.make_node("Cast", [in_name], ["x"], to=TensorProto.FLOAT))
    else:
        nodes[0].input[0] = in_name
    graph = helper.make_graph(
        nodes,
        "tiny",
        [helper.make_tensor_value_info(in_name, in_type, [1, 3, h, w])],
        [helper.make_tensor_value_info(out_name, TensorProto.FLOAT, [1, out_ch, h, w])],
        inits,
    )
    m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    onnx.checker.check_model(m)
    onnx.save(m, str(path))
    return path


def test_segments_at_camera_resolution_through_model_resolution(tmp_path):
    seg = OnnxSegmenter(_model(tmp_path / "m.onnx"), threads=1)
    assert isinstance(seg, Segmenter)
    assert seg.size == (32, 24)
    img = np.full((96, 128, 3), 60, np.uint8)
    img[:, 40:56] = 240  # a bright stripe (4 model pixels wide)
    img[60:90, 80:120] = (230, 20, 20)  # a red block
    m = seg.segment(img)
    assert m.shape == (96, 128) and m.dtype == np.uint8
    assert (m[:, 42:54] == SegClass.MARKING).all()
    assert (m[64:86, 84:116] == SegClass.VEHICLE).all()
    assert (m[:, :30] == SegClass.GROUND).all()
    lab = OnnxSegmenter(tmp_path / "m.onnx", upsample="labels").segment(img)
    assert (lab[:, 44:52] == SegClass.MARKING).all()
    assert seg.logits(img).shape == (4, 24, 32)


def test_image_at_model_resolution_is_not_resized(tmp_path):
    seg = OnnxSegmenter(_model(tmp_path / "m.onnx"))
    img = np.zeros((24, 32, 3), np.uint8)
    img[5, 7] = 255
    m = seg.segment(img)
    assert m[5, 7] == SegClass.MARKING and (m == SegClass.MARKING).sum() == 1


@pytest.mark.parametrize(
    "kwargs, what",
    [
        (dict(out_ch=3), "output shape"),
        (dict(in_name="input"), "inputs are"),
        (dict(out_name="out"), "outputs are"),
        (dict(in_type=TensorProto.UINT8), "input type"),
    ],
)
def test_wrong_io_fails_at_load_naming_file_and_expected_io(tmp_path, kwargs, what):
    p = _model(tmp_path / "bad.onnx", **kwargs)
    with pytest.raises(ValueError) as e:
        OnnxSegmenter(p)
    msg = str(e.value)
    assert str(p) in msg and what in msg
    assert 'input "image" float32 [1,3,H,W]' in msg and 'output "logits" float32 [1,4,H,W]' in msg


def test_corrupt_and_missing_files_fail_clearly(tmp_path):
    p = tmp_path / "corrupt.onnx"
    p.write_bytes(b"\x08\x07garbage" * 50)
    with pytest.raises(ValueError, match="not a readable ONNX model") as e:
        OnnxSegmenter(p)
    assert str(p) in str(e.value) and '"logits"' in str(e.value)
    with pytest.raises(ValueError, match="no such ONNX model file"):
        OnnxSegmenter(tmp_path / "missing.onnx")


def test_input_size_must_agree_with_fixed_model_and_image_is_checked(tmp_path):
    p = _model(tmp_path / "m.onnx")
    with pytest.raises(ValueError, match="fixed at"):
        OnnxSegmenter(p, input_size=(320, 240))
    seg = OnnxSegmenter(p, input_size=(32, 24))
    with pytest.raises(ValueError, match="uint8 RGB"):
        seg.segment(np.zeros((24, 32), np.uint8))
    with pytest.raises(ValueError, match="upsample"):
        OnnxSegmenter(p, upsample="cubic")


SHIPPED = __import__("pathlib").Path(__file__).resolve().parents[2] / "assets" / "models" / "seg.onnx"


@pytest.mark.skipif(not SHIPPED.is_file(), reason="no shipped model")
def test_shipped_model_has_the_documented_io_and_segments_a_frame():
    seg = OnnxSegmenter(SHIPPED, threads=1)
    assert seg.size == (640, 480)  # camera resolution, no resizing
    assert SHIPPED.stat().st_size < 4 * 1024 * 1024
    rng = np.random.default_rng(0)
    img = rng.integers(40, 70, (480, 640, 3)).astype(np.uint8)  # dark asphalt-like noise
    img[300:480, 300:312] = 235  # a bright painted stripe on the near ground
    m = seg.segment(img)
    assert m.shape == (480, 640) and set(np.unique(m)) <= {int(c) for c in SegClass}
    assert (m[320:470, 302:310] == SegClass.MARKING).mean() > 0.5
    assert (m[320:470, 100:200] == SegClass.MARKING).mean() < 0.05


def test_argmax_matches_numpy_including_ties():
    from perception.cnn import _argmax0

    rng = np.random.default_rng(1)
    lg = rng.integers(0, 3, (4, 30, 40)).astype(np.float32)  # many ties: the first maximum must win
    assert np.array_equal(_argmax0(lg), np.argmax(lg, axis=0).astype(np.uint8))
    lg = rng.normal(size=(4, 30, 40)).astype(np.float32)
    assert np.array_equal(_argmax0(lg), np.argmax(lg, axis=0))
