"""The segmentation CNNs (PyTorch, extra ``train``): the U-Net, the half- and quarter-resolution nets, and
loading weights back from an exported ``.onnx`` file."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from perception.types import SegClass

TORCH_HINT = 'torch is needed for training: pip install "spr-twin[train]" (torch==2.13.0, CPU)'


CHANNELS = (8, 16, 32, 48)


REFINE = 16  # hidden channels of the v2 sub-pixel correction (0: the v1 model)


FAST_CHANNELS = (16, 32, 32, 48)


QUARTER_CHANNELS = (16, 32, 48, 64)


QUARTER_HIDDEN = 32


ARCHS = (
    "unet",
    "fast",
    "quarter",
)  # v3 ("fast") channels at 1/2…1/16 of the input, v4 ("quarter") at 1/4…1/32


_FAST_MULTIPLE = {"fast": 16, "quarter": 32}  # H, W of the fast-family nets must be multiples of these


def _torch():
    try:
        import torch
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError(TORCH_HINT) from err
    return torch


def _block(torch, cin: int, cout: int, bn: bool = False):
    """3×3 conv (+ batch-norm) + ReLU."""
    nn = torch.nn
    if bn:
        return nn.Sequential(
            nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)
        )
    return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1), nn.ReLU(inplace=True))


def _up(t):
    """Bilinear 2× up-sampling."""
    return _torch().nn.functional.interpolate(t, scale_factor=2.0, mode="bilinear", align_corners=False)


def build_model(channels: tuple[int, ...] = CHANNELS, refine: int = REFINE):
    """The U-Net (a ``torch.nn.Module``: float [B,3,H,W] in 0..1 → logits [B,4,H,W]).

    ``refine`` = 0 (v1, H, W multiples of 8): the U-Net at the input resolution, conv + batch-norm + ReLU
    blocks. ``refine`` > 0 (v2, H, W multiples of 16): the same U-Net (conv + bias + ReLU, no
    batch-norm, so v1's fused weights load unchanged) at half the input resolution: its first conv is
    6×6 with stride 2 on the full-resolution image (it sees every pixel, so 1-pixel lines are not
    averaged away), and each half-resolution cell predicts the logits of its own 2×2 pixels with a 2×2
    stride-2 transposed conv (a sub-pixel head) on the decoder features and a correction branch
    (``refine`` channels: 1×1 conv of the decoder features + 2×2 stride-2 conv of the image, ReLU).
    The correction's head weights start at zero. No convolution runs at full resolution."""
    torch = _torch()
    nn = torch.nn
    F = torch.nn.functional
    bn = refine <= 0
    k = len(SegClass)

    def block(cin, cout):
        return _block(torch, cin, cout, bn)

    class SmallUNet(nn.Module):
        def __init__(self):
            super().__init__()
            c1, c2, c3, c4 = channels
            self.register_buffer("mean", torch.tensor([0.45, 0.45, 0.45]).view(1, 3, 1, 1))
            self.register_buffer("std", torch.tensor([0.25, 0.25, 0.25]).view(1, 3, 1, 1))
            first = (
                block(3, c1)
                if bn
                else nn.Sequential(nn.Conv2d(3, c1, 6, stride=2, padding=2), nn.ReLU(inplace=True))
            )
            self.e1 = nn.Sequential(first, block(c1, c1))
            self.e2 = nn.Sequential(block(c1, c2), block(c2, c2))
            self.e3 = nn.Sequential(block(c2, c3), block(c3, c3))
            self.e4 = block(c3, c4)
            self.d3 = block(c4 + c3, c3)
            self.d2 = block(c3 + c2, c2)
            self.d1 = block(c2 + c1, c1)
            if bn:
                self.head = nn.Conv2d(c1, k, 1)
            else:
                self.rf = nn.Conv2d(c1, refine, 1)
                self.rx = nn.Conv2d(3, refine, 2, stride=2, bias=False)
                self.head = nn.ConvTranspose2d(c1 + refine, k, 2, stride=2)

        def forward(self, x):
            x = (x - self.mean) / self.std
            f1 = self.e1(x)
            f2 = self.e2(F.max_pool2d(f1, 2))
            f3 = self.e3(F.max_pool2d(f2, 2))
            f4 = self.e4(F.max_pool2d(f3, 2))
            y = self.d3(torch.cat((_up(f4), f3), 1))
            y = self.d2(torch.cat((_up(y), f2), 1))
            y = self.d1(torch.cat((_up(y), f1), 1))
            if bn:
                return self.head(y)
            r = F.relu(self.rf(y) + self.rx(x))
            return self.head(torch.cat((y, r), 1))

    model = SmallUNet()
    if not bn:
        with torch.no_grad():
            model.head.weight[channels[0] :].zero_()
    return model


def build_fast_model(channels: tuple[int, ...] = FAST_CHANNELS, stride: int = 2, hidden: int = 0):
    """The ``fast`` net (``arch="fast"``; ``stride`` 2, ``hidden`` 0): everything at half the input
    resolution or below, sub-pixel 2×2 head, slimmed for onnxruntime's CPU kernels, which block
    channels by 16 on AVX-512 (so an 8-channel layer costs what a 16-channel one does), at about half
    the multiply-adds of the refine layout:

    - no normalisation layer (the first conv works on 0..1 RGB; two full-resolution passes saved);
    - a 2×2 stride-2 first conv (space-to-depth: every pixel reaches the net once) and one 3×3 block at
      half resolution (16 channels) as the only spatial filter there;
    - encoder blocks at 1/4 (16→32), 1/8 (32→32 twice) and 1/16 (32→48);
    - additive skips (sum, not concatenation) at 1/4 and 1/2, one 3×3 block at 1/8 and 1/4;
    - at 1/2: ReLU(up(decoder) + skip + the first conv's output, i.e. the image's own 2×2 blocks) →
      2×2 stride-2 transposed conv to the four class logits of each pixel.
    H, W must be multiples of 16.

    v4 (``arch="quarter"``, :func:`build_quarter_model`) is the same net one octave down: a 4×4
    stride-4 first conv, stages at 1/4…1/32, and a sub-pixel 4×4 head after a 1×1 ``hidden``-channel
    layer with ReLU (the 16 features of a 4×4 block reach its 64 logits through one non-linearity);
    H, W multiples of 32."""
    torch = _torch()
    nn = torch.nn
    F = torch.nn.functional
    k = len(SegClass)
    c1, c2, c3, c4 = channels

    def block(cin, cout):
        return _block(torch, cin, cout)

    class FastUNet(nn.Module):
        def __init__(self):
            super().__init__()
            self.s2d = nn.Conv2d(3, c1, stride, stride=stride)
            self.e1 = block(c1, c1)
            self.e2 = block(c1, c2)
            self.e3 = nn.Sequential(block(c2, c3), block(c3, c3))
            self.e4 = block(c3, c4)
            self.p4 = nn.Conv2d(c4, c3, 1)
            self.d3 = block(c3, c2)
            self.d2 = block(c2, c1)
            if hidden:
                self.hid = nn.Conv2d(c1, hidden, 1)
            self.head = nn.ConvTranspose2d(hidden or c1, k, stride, stride=stride)
            with torch.no_grad():  # a rough 0..1 → zero-mean input scaling for the first conv
                self.s2d.bias.sub_(0.45 * self.s2d.weight.sum(dim=(1, 2, 3)))

        def forward(self, x):
            s0 = self.s2d(x)
            f1 = self.e1(F.relu(s0))
            f2 = self.e2(F.max_pool2d(f1, 2))
            f3 = self.e3(F.max_pool2d(f2, 2))
            f4 = self.e4(F.max_pool2d(f3, 2))
            y = self.d3(_up(self.p4(f4)) + f3)
            y = self.d2(_up(y) + f2)
            y = F.relu(_up(y) + f1 + s0)
            if hidden:
                y = F.relu(self.hid(y))
            return self.head(y)

    return FastUNet()


def build_quarter_model():
    """The v4 net (``arch="quarter"``): :func:`build_fast_model` at 1/4…1/32 of the input."""
    return build_fast_model(QUARTER_CHANNELS, stride=4, hidden=QUARTER_HIDDEN)


def load_onnx_weights(model, onnx_path: Path) -> bool:
    """Copy an exported ``.onnx`` file's weights into ``model`` when the file is the same architecture
    (every parameter found by name with the same shape: what :func:`export_onnx` writes); False, and
    ``model`` unchanged, otherwise."""
    import onnx
    from onnx import numpy_helper

    torch = _torch()
    inits = {t.name: numpy_helper.to_array(t) for t in onnx.load(str(onnx_path)).graph.initializer}
    params = dict(model.named_parameters())
    if any(n not in inits or tuple(inits[n].shape) != tuple(p.shape) for n, p in params.items()):
        return False
    with torch.no_grad():
        for n, p in params.items():
            p.copy_(torch.from_numpy(np.array(inits[n], dtype=np.float32)))
    return True


def load_v1_weights(model, onnx_path: Path) -> None:
    """Start a v2 (``refine`` > 0) model as a v1 ``seg.onnx`` (batch-norm-fused convs in graph order e1,
    e2, e3, e4, d3, d2, d1, head): the 6×6 stride-2 first conv is v1's 3×3 conv on the 2×2-averaged
    image and the sub-pixel head repeats each v1 logit over its 2×2 pixels (the correction branch is
    off: zero head weights)."""
    torch = _torch()
    import onnx
    from onnx import numpy_helper

    g = onnx.load(str(onnx_path)).graph
    init = {i.name: numpy_helper.to_array(i) for i in g.initializer}
    convs = [n for n in g.node if n.op_type == "Conv"]
    mods = [
        m
        for name, m in model.named_modules()
        if isinstance(m, (torch.nn.Conv2d, torch.nn.ConvTranspose2d)) and name not in ("rf", "rx")
    ]
    if len(convs) != len(mods):
        raise ValueError(f"{onnx_path}: {len(convs)} convs, the model has {len(mods)}")
    with torch.no_grad():
        for j, (node, m) in enumerate(zip(convs, mods)):
            w, b = init[node.input[1]].copy(), init[node.input[2]].copy()
            if j == 0:  # [8, 3, 3, 3] -> [8, 3, 6, 6]: each tap covers a 2x2 pixel block
                w = np.repeat(np.repeat(w, 2, axis=2), 2, axis=3) / 4.0
            elif j == len(mods) - 1:  # head [4, 8, 1, 1] -> ConvTranspose [8 (+refine), 4, 2, 2]
                full = np.zeros(tuple(m.weight.shape), np.float32)
                full[: w.shape[1]] = np.repeat(np.repeat(w.transpose(1, 0, 2, 3), 2, axis=2), 2, axis=3)
                w = full
            if tuple(w.shape) != tuple(m.weight.shape):
                raise ValueError(
                    f"{onnx_path}: conv {node.input[1]} is {w.shape}, expected {tuple(m.weight.shape)}"
                )
            m.weight.copy_(torch.from_numpy(np.ascontiguousarray(w, dtype=np.float32)))
            m.bias.copy_(torch.from_numpy(np.ascontiguousarray(b, dtype=np.float32)))
