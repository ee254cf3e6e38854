"""CNN segmenter run by onnxruntime on the CPU (docs/perception.md).

The model I/O is fixed so that a model trained elsewhere (e.g. on real images) can be dropped in:

* input ``"image"``: float32 ``[1, 3, H, W]``, RGB, values in 0..1 (no mean/std: any normalisation
  belongs inside the model), at the model's own fixed resolution (the shipped model: the camera's
  640×480, its U-Net working at a quarter of the resolution and below inside the graph, see
  ``assets/models/MODEL_CARD.md``), or any H, W (multiples of the model's stride) for a fully
  convolutional model exported with symbolic H, W (what ``spr train seg`` writes);
* output ``"logits"``: float32 ``[1, 4, H, W]``, one channel per :class:`perception.types.SegClass`
  (GROUND, MARKING, VEHICLE, OTHER), same H, W as the input.

A model with fixed H, W: ``OnnxSegmenter.segment`` resizes the image to that size (area filter) unless it
is already that size. A model with symbolic H, W: the image is scaled, its aspect kept, to fit the
model's *nominal* frame (its training frames' size, e.g. 640×480: a camera frame of that size is fed
unchanged; a 320×160 bird's-eye image runs at 640×320), then padded (edge pixels
repeated) to a multiple of the model's stride. The model file says both in its metadata
(:data:`META_NOMINAL`, :data:`META_MULTIPLE`; :data:`NOMINAL_SIZE` and 32 when it does not). The logits
are resized back bilinearly if they are not at the image's size, and the arg-max taken, so
``segment`` returns a mask at the image's resolution like every
:class:`perception.segmentation.Segmenter`. A graph whose inputs/outputs do not match, or a file that is
not a readable ONNX model, fails at load with a ``ValueError`` naming the file and the expected I/O.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import onnxruntime as ort

from perception.types import SegClass

INPUT_NAME = "image"
OUTPUT_NAME = "logits"
NUM_CLASSES = len(SegClass)
NOMINAL_SIZE = (640, 480)  # (W, H) [px] a symbolic-size model's frame when its metadata does not say
META_NOMINAL = "spr.nominal_size"  # model metadata: "WxH" of the frames the model was trained on
META_MULTIPLE = "spr.multiple"  # model metadata: H, W must be multiples of this (the net's stride)
EXPECTED_IO = (
    f'input "{INPUT_NAME}" float32 [1,3,H,W] (RGB in 0..1) -> output "{OUTPUT_NAME}" float32 '
    f"[1,{NUM_CLASSES},H,W] (classes {', '.join(c.name for c in SegClass)})"
)


def _argmax0(lg: np.ndarray) -> np.ndarray:
    """uint8 arg-max over axis 0 of (C, H, W) logits (first maximum wins, like ``np.argmax``; about twice
    as fast for C = 4)."""
    best = lg[0].copy()
    idx = np.zeros(lg.shape[1:], np.uint8)
    for c in range(1, lg.shape[0]):
        better = lg[c] > best
        idx[better] = c
        np.maximum(best, lg[c], out=best)
    return idx


def _dim(d) -> int | None:
    return d if isinstance(d, int) and d > 0 else None


class OnnxSegmenter:
    """:class:`perception.segmentation.Segmenter` backed by an ONNX model with the fixed I/O above.

    path: the ``.onnx`` file. threads: onnxruntime intra-op threads (1 leaves the other core free).
    input_size: (W, H) [px] to feed a model whose H, W are symbolic at that fixed size instead of the
    aspect-keeping fit above; a model with fixed H, W uses those (``input_size``, if given, must then
    agree). upsample: ``"logits"`` (bilinear logits, then arg-max: smoother line edges) or ``"labels"``
    (arg-max at model resolution, nearest-neighbour up: cheaper). ``size``: the fixed or nominal (W, H);
    ``dynamic``: True when the image size decides the model's input size.
    """

    def __init__(
        self,
        path: str | Path,
        threads: int = 1,
        input_size: tuple[int, int] | None = None,
        upsample: str = "logits",
    ):
        self.path = Path(path)
        if upsample not in ("logits", "labels"):
            raise ValueError(f"upsample must be 'logits' or 'labels', got {upsample!r}")
        self.upsample = upsample
        if not self.path.is_file():
            raise ValueError(f"{self.path}: no such ONNX model file (expected {EXPECTED_IO})")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = max(1, int(threads))
        opts.inter_op_num_threads = 1
        opts.log_severity_level = 3
        try:
            self._sess = ort.InferenceSession(
                str(self.path), sess_options=opts, providers=["CPUExecutionProvider"]
            )
        except Exception as err:  # onnxruntime raises several types for unreadable models
            first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            raise ValueError(
                f"{self.path}: not a readable ONNX model ({first}); expected {EXPECTED_IO}"
            ) from None
        self.dynamic = False
        self.multiple = 32
        self.size = self._validate(input_size)

    def _bad(self, what: str) -> ValueError:
        return ValueError(f"{self.path}: {what}; expected {EXPECTED_IO}")

    def _validate(self, input_size: tuple[int, int] | None) -> tuple[int, int]:
        ins, outs = self._sess.get_inputs(), self._sess.get_outputs()
        if len(ins) != 1 or ins[0].name != INPUT_NAME:
            raise self._bad(f"inputs are {[i.name for i in ins]}")
        if len(outs) < 1 or outs[0].name != OUTPUT_NAME:
            raise self._bad(f"outputs are {[o.name for o in outs]}")
        i, o = ins[0], outs[0]
        if i.type != "tensor(float)" or o.type != "tensor(float)":
            raise self._bad(f"input type {i.type}, output type {o.type}")
        if len(i.shape) != 4 or len(o.shape) != 4:
            raise self._bad(f"input shape {i.shape}, output shape {o.shape}")
        if _dim(i.shape[1]) != 3 or _dim(o.shape[1]) != NUM_CLASSES:
            raise self._bad(f"input shape {i.shape}, output shape {o.shape}")
        if i.shape[0] not in (1, None) and not isinstance(i.shape[0], str):
            raise self._bad(f"input batch {i.shape[0]}")
        h, w = _dim(i.shape[2]), _dim(i.shape[3])
        for a, b in ((o.shape[2], h), (o.shape[3], w)):
            if _dim(a) is not None and b is not None and a != b:
                raise self._bad(f"input shape {i.shape}, output shape {o.shape} (H, W differ)")
        if h is not None and w is not None:
            if input_size is not None and tuple(input_size) != (w, h):
                raise self._bad(f"model is fixed at W×H {w}×{h}, asked for {input_size[0]}×{input_size[1]}")
            return (w, h)
        if input_size is not None:
            return tuple(int(v) for v in input_size)
        meta = self._sess.get_modelmeta().custom_metadata_map
        try:
            nominal = tuple(int(v) for v in meta.get(META_NOMINAL, "").lower().split("x"))
            if len(nominal) != 2 or min(nominal) < 1:
                raise ValueError
        except ValueError:
            nominal = NOMINAL_SIZE
        try:
            self.multiple = max(1, int(meta.get(META_MULTIPLE, "32")))
        except ValueError:
            raise self._bad(f"metadata {META_MULTIPLE} = {meta[META_MULTIPLE]!r} is not an integer") from None
        self.dynamic = True
        return nominal

    def input_shape(self, width: int, height: int) -> tuple[int, int]:
        """(W, H) [px] the image is scaled to before padding (the model's fixed size, or the fit into the
        nominal frame for a symbolic-size model)."""
        if not self.dynamic:
            return self.size
        nw, nh = self.size
        scale = min(nw / width, nh / height)
        return max(1, int(round(width * scale))), max(1, int(round(height * scale)))

    def logits(self, rgb: np.ndarray) -> np.ndarray:
        """(4, h, w) float32 logits at the model resolution (:meth:`input_shape`) for an (H,W,3) uint8 RGB
        image."""
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"expected an (H,W,3) uint8 RGB image, got shape {rgb.shape} dtype {rgb.dtype}")
        w, h = self.input_shape(rgb.shape[1], rgb.shape[0])
        if rgb.shape[:2] != (h, w):
            shrink = w < rgb.shape[1]
            rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
        ph, pw = (-h) % self.multiple, (-w) % self.multiple
        if self.dynamic and (ph or pw):
            rgb = cv2.copyMakeBorder(rgb, 0, ph, 0, pw, cv2.BORDER_REPLICATE)
        x = np.ascontiguousarray(rgb.transpose(2, 0, 1)[None], dtype=np.float32) * np.float32(1.0 / 255.0)
        out = self._sess.run([OUTPUT_NAME], {INPUT_NAME: x})[0]
        want = (1, NUM_CLASSES, *rgb.shape[:2])
        if out.shape != want:
            raise ValueError(f"{self.path}: model returned {out.shape}, expected {want}")
        return out[0, :, :h, :w]

    def segment(self, rgb: np.ndarray) -> np.ndarray:
        """(H,W) uint8 ``SegClass`` mask at the resolution of the (H,W,3) uint8 RGB input."""
        H, W = np.asarray(rgb).shape[:2]
        lg = self.logits(rgb)
        if lg.shape[1:] == (H, W):
            return _argmax0(lg)
        if self.upsample == "labels":
            lab = np.argmax(lg, axis=0).astype(np.uint8)
            return cv2.resize(lab, (W, H), interpolation=cv2.INTER_NEAREST)
        up = cv2.resize(np.ascontiguousarray(lg.transpose(1, 2, 0)), (W, H), interpolation=cv2.INTER_LINEAR)
        return np.argmax(up, axis=2).astype(np.uint8)
