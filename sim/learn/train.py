"""Train the CNN segmenter on twin-rendered data and export it to ONNX (DESIGN.md §9.1, extra ``train``).

Model: a small U-Net (:func:`build_model`, ~64 k parameters): four encoder stages of two 3×3
conv + batch-norm + ReLU blocks at 1, 1/2, 1/4, 1/8 resolution (8, 16, 32, 48 channels; the 1/8 stage
has one block), bilinear up-sampling with skip concatenation and one block per decoder stage, and a 1×1
head to the four :class:`perception.types.SegClass` logits (v1). v2 (the default, ``refine`` > 0) runs
that U-Net at half the input resolution without batch-norm (6×6 stride-2 first conv on the full image,
2×2 sub-pixel transposed-conv head + a small correction branch), so a 640×480 model costs about what
v1 cost at 320×240 while every camera pixel reaches the net; it can start from v1's weights
(:func:`load_v1_weights`) and is fine-tuned on camera-size crops. v3 (``arch="fast"``,
:func:`build_fast_model`) keeps v2's layout, slimmed for onnxruntime's CPU kernels (~1.7× faster);
v4 (``arch="quarter"``, :func:`build_quarter_model`, the shipped model) is v3 one octave down (another
~1.85×).
Any model can continue training from a file it exported (:func:`load_onnx_weights`).

Training: random crops of the dataset frames (a fully convolutional net trains on crops and runs on
whole frames), horizontal flips, brightness/contrast/colour jitter; loss = class-weighted cross-entropy
+ soft Dice on MARKING (thin lines are a small fraction of the pixels); AdamW with a warm-up + cosine
schedule (warm-up, cosine decay on the larger of step and wall-clock progress), for a fixed wall-clock
budget or a number of steps.

Export: ``torch.onnx.export(..., dynamo=False)`` (the dynamo exporter needs onnxscript, DESIGN.md §15)
with the fixed I/O of :mod:`perception.cnn`: input ``image`` float32 [1,3,H,W] RGB in 0..1 at the model
resolution, output ``logits`` float32 [1,4,H,W]. The exported file is checked by loading it with
:class:`perception.cnn.OnnxSegmenter` and comparing its output with torch's.

torch is imported lazily: without it every entry point fails with the install hint.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from perception.types import SegClass

TORCH_HINT = 'torch is needed for training: pip install "spr-twin[train]" (torch==2.13.0, CPU)'
CHANNELS = (8, 16, 32, 48)
REFINE = 16  # hidden channels of the v2 sub-pixel correction (0: the v1 model)
FAST_CHANNELS = (16, 32, 32, 48)
QUARTER_CHANNELS = (16, 32, 48, 64)
QUARTER_HIDDEN = 32
ARCHS = ("unet", "fast", "quarter")  # v3 ("fast") channels at 1/2…1/16 of the input, v4 ("quarter") at 1/4…1/32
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
        return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))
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
            first = block(3, c1) if bn else nn.Sequential(nn.Conv2d(3, c1, 6, stride=2, padding=2), nn.ReLU(inplace=True))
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
            model.head.weight[channels[0]:].zero_()
    return model


def build_fast_model(channels: tuple[int, ...] = FAST_CHANNELS, stride: int = 2, hidden: int = 0):
    """The v3 net (``arch="fast"``; ``stride`` 2, ``hidden`` 0): the v2 layout (everything at half the input resolution or below,
    sub-pixel 2×2 head) slimmed for onnxruntime's CPU kernels, which block channels by 16 on AVX-512
    (so an 8-channel layer costs what a 16-channel one does), at about half v2's multiply-adds:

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
    mods = [m for name, m in model.named_modules() if isinstance(m, (torch.nn.Conv2d, torch.nn.ConvTranspose2d))
            and name not in ("rf", "rx")]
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
                raise ValueError(f"{onnx_path}: conv {node.input[1]} is {w.shape}, expected {tuple(m.weight.shape)}")
            m.weight.copy_(torch.from_numpy(np.ascontiguousarray(w, dtype=np.float32)))
            m.bias.copy_(torch.from_numpy(np.ascontiguousarray(b, dtype=np.float32)))


@dataclass(frozen=True)
class TrainConfig:
    """Training settings: crop (W, H) [px] of the stored frames; batch size; learning rate; AdamW weight
    decay; stop at ``max_steps`` or after ``budget_s`` [s] of wall time, whichever first; torch CPU
    threads; class weights of the cross-entropy (GROUND, MARKING, VEHICLE, OTHER); Dice weight; seed;
    fraction of frames held out for validation; re-read the dataset folders every ``reload_every`` steps
    (0: never) to use frames a running ``spr dataset`` adds; ``arch``: ``"unet"`` (:func:`build_model`,
    v1 with ``refine`` 0, v2 otherwise), ``"fast"`` (:func:`build_fast_model`, v3) or ``"quarter"``
    (:func:`build_quarter_model`, v4); ``refine``: see
    :func:`build_model`; ``init``: an ``.onnx`` whose weights start the model: one this code exported
    for the same architecture (:func:`load_onnx_weights`, to continue training), or a v1 file to start
    a v2 model (:func:`load_v1_weights`)."""

    crop: tuple[int, int] = (128, 96)
    batch: int = 8
    lr: float = 4e-3
    weight_decay: float = 1e-4
    max_steps: int = 4000
    budget_s: float = 20 * 60.0
    threads: int = 1
    class_weights: tuple[float, float, float, float] = (1.0, 3.0, 1.5, 1.0)
    dice_weight: float = 0.5
    seed: int = 0
    val_fraction: float = 0.05
    reload_every: int = 100
    refine: int = REFINE
    init: str | None = None
    arch: str = "unet"

    def __post_init__(self):
        if self.arch not in ARCHS:
            raise ValueError(f"arch: {self.arch!r} is not one of {', '.join(ARCHS)}")


class _FramePool:
    """Frames of dataset folders held in memory; :meth:`refresh` picks up frames a still-running
    ``spr dataset`` has added to ``meta.json`` since (so training can start before rendering ends).
    Every ``1/val_fraction``-th frame of each folder is held out for validation."""

    def __init__(self, folders: list[Path], val_fraction: float, multiple: int = 16):
        import cv2

        self.multiple = multiple
        self._cv2 = cv2
        self.folders = folders
        self.every = max(2, int(round(1.0 / val_fraction))) if val_fraction > 0 else 0
        self.seen: list[set[str]] = [set() for _ in folders]
        self._img: list[np.ndarray] = []
        self._lab: list[np.ndarray] = []
        self.train_idx: list[int] = []
        self.val_idx: list[int] = []
        self.appearances: set[str] = set()
        self.size: tuple[int, int] | None = None

    def refresh(self) -> bool:
        """Load new frames; True if any were added."""
        added = False
        for fi, folder in enumerate(self.folders):
            meta_path = folder / "meta.json"
            if not meta_path.is_file():
                raise FileNotFoundError(f"{folder}: no meta.json (not an `spr dataset` folder)")
            for k, f in enumerate(json.loads(meta_path.read_text())["frames"]):
                if f["image"] in self.seen[fi]:
                    continue
                bgr = self._cv2.imread(str(folder / f["image"]), self._cv2.IMREAD_COLOR)
                lab = self._cv2.imread(str(folder / f["label"]), self._cv2.IMREAD_UNCHANGED)
                if bgr is None or lab is None:
                    raise ValueError(f"{folder}: cannot read {f['image']} or {f['label']}")
                size = (bgr.shape[1], bgr.shape[0])
                if self.size is None:
                    if size[0] % self.multiple or size[1] % self.multiple:
                        raise ValueError(f"{folder}: frame size {size[0]}x{size[1]} must be a multiple of {self.multiple}")
                    self.size = size
                elif size != self.size:
                    raise ValueError(f"{folder}: frame size {size} differs from {self.size}")
                self.seen[fi].add(f["image"])
                (self.val_idx if self.every and k % self.every == self.every - 1 else self.train_idx).append(len(self._img))
                self._img.append(bgr[:, :, ::-1].copy())
                self._lab.append(lab)
                self.appearances.add(f.get("appearance", "?"))
                added = True
        if not self.train_idx and self.val_idx:  # tiny sets: train on everything
            self.train_idx = list(self.val_idx)
        return added

    def images(self, idx) -> np.ndarray:
        return np.stack([self._img[i] for i in idx])

    def labels(self, idx) -> np.ndarray:
        return np.stack([self._lab[i] for i in idx])


def load_dataset(folder: Path) -> tuple[np.ndarray, np.ndarray, dict]:
    """(images N×H×W×3 uint8, labels N×H×W uint8 SegClass, meta) of an ``spr dataset`` folder."""
    import cv2

    folder = Path(folder)
    meta_path = folder / "meta.json"
    if not meta_path.is_file():
        raise FileNotFoundError(f"{folder}: no meta.json (not an `spr dataset` folder)")
    meta = json.loads(meta_path.read_text())
    frames = meta["frames"]
    if not frames:
        raise ValueError(f"{folder}: the dataset has no frames")
    imgs, labs = [], []
    for f in frames:
        bgr = cv2.imread(str(folder / f["image"]), cv2.IMREAD_COLOR)
        lab = cv2.imread(str(folder / f["label"]), cv2.IMREAD_UNCHANGED)
        if bgr is None or lab is None:
            raise ValueError(f"{folder}: cannot read {f['image']} or {f['label']}")
        imgs.append(bgr[:, :, ::-1])
        labs.append(lab)
    return np.stack(imgs), np.stack(labs), meta


def _augment(img, lab, rng: np.random.Generator, crop: tuple[int, int], multiple: int = 16):
    """Random crop (W, H a multiple of ``multiple``), flip and photometric jitter of a batch."""
    n, h, w, _ = img.shape
    cw, ch = min(crop[0], w) // multiple * multiple, min(crop[1], h) // multiple * multiple
    xs, ys = [], []
    for k in range(n):
        x0 = int(rng.integers(0, w - cw + 1))
        y0 = int(rng.integers(0, h - ch + 1))
        xs.append(img[k, y0 : y0 + ch, x0 : x0 + cw])
        ys.append(lab[k, y0 : y0 + ch, x0 : x0 + cw])
    x = np.stack(xs).astype(np.float32) / 255.0
    y = np.stack(ys).astype(np.int64)
    flip = rng.random(n) < 0.5
    x[flip] = x[flip, :, ::-1]
    y[flip] = y[flip, :, ::-1]
    gain = rng.uniform(0.6, 1.4, (n, 1, 1, 1)).astype(np.float32)
    bias = rng.uniform(-0.1, 0.1, (n, 1, 1, 1)).astype(np.float32)
    tint = rng.uniform(0.9, 1.1, (n, 1, 1, 3)).astype(np.float32)
    mean = x.mean(axis=(1, 2, 3), keepdims=True)
    contrast = rng.uniform(0.7, 1.3, (n, 1, 1, 1)).astype(np.float32)
    x = ((x - mean) * contrast + mean) * gain * tint + bias
    x += rng.normal(0.0, 0.01, x.shape).astype(np.float32) * rng.uniform(0, 2, (n, 1, 1, 1)).astype(np.float32)
    return np.clip(x, 0.0, 1.0).transpose(0, 3, 1, 2).copy(), y.copy()


def confusion(pred: np.ndarray, gt: np.ndarray, n: int = len(SegClass)) -> np.ndarray:
    """n×n confusion matrix (rows = ground truth) of two label arrays."""
    return np.bincount(gt.ravel().astype(np.int64) * n + pred.ravel().astype(np.int64), minlength=n * n).reshape(n, n)


def iou_from_confusion(cm: np.ndarray) -> dict[str, float]:
    """Per-class IoU (NaN for a class absent from both) keyed by SegClass name."""
    tp = np.diag(cm).astype(float)
    union = cm.sum(0) + cm.sum(1) - tp
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = tp / union
    return {c.name: float(iou[c]) for c in SegClass}


def train(
    data: Path | list[Path],
    out: Path,
    cfg: TrainConfig = TrainConfig(),
    progress=None,
    log=print,
) -> dict:
    """Train on one or more dataset folders, export ``out`` (.onnx), return a summary dict.

    ``progress(step, total, loss)`` is called every step when given.
    """
    torch = _torch()
    F = torch.nn.functional
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(max(1, cfg.threads))
    rng = np.random.default_rng(cfg.seed)
    folders = [Path(data)] if isinstance(data, (str, Path)) else [Path(d) for d in data]
    fast = cfg.arch in _FAST_MULTIPLE
    multiple = _FAST_MULTIPLE[cfg.arch] if fast else 16 if cfg.refine > 0 else 8
    pool = _FramePool(folders, cfg.val_fraction, multiple)
    pool.refresh()
    if not pool.train_idx:
        raise ValueError(f"{', '.join(map(str, folders))}: no training frames")
    log(f"training on {len(pool.train_idx)} frames ({pool.size[0]}x{pool.size[1]}), validating on {len(pool.val_idx)}")

    model = {"fast": build_fast_model, "quarter": build_quarter_model}.get(cfg.arch, lambda: build_model(refine=cfg.refine))()
    if cfg.init:
        if load_onnx_weights(model, Path(cfg.init)):
            log(f"continuing from {cfg.init}")
        elif fast or cfg.refine <= 0:
            raise ValueError(f"init: {cfg.init} is not a {cfg.arch} model exported by this code")
        else:
            load_v1_weights(model, Path(cfg.init))
            log(f"started from {cfg.init} (v1 weights)")
    n_params = sum(p.numel() for p in model.parameters())
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    weights = torch.tensor(cfg.class_weights, dtype=torch.float32)
    t0 = time.monotonic()
    step, loss_ema = 0, None
    model.train()
    while step < cfg.max_steps and time.monotonic() - t0 < cfg.budget_s:
        if cfg.reload_every and step and step % cfg.reload_every == 0 and pool.refresh():
            log(f"step {step}: now {len(pool.train_idx)} training frames")
        # schedule on the larger of step and time progress: warm-up, then cosine to 2 % of lr
        prog = max(step / cfg.max_steps, (time.monotonic() - t0) / cfg.budget_s)
        lr = cfg.lr * (prog / 0.05 if prog < 0.05 else 0.02 + 0.98 * 0.5 * (1 + np.cos(np.pi * (prog - 0.05) / 0.95)))
        for g in opt.param_groups:
            g["lr"] = lr
        b = rng.choice(pool.train_idx, size=cfg.batch, replace=len(pool.train_idx) < cfg.batch)
        x, y = _augment(pool.images(b), pool.labels(b), rng, cfg.crop, multiple)
        xt, yt = torch.from_numpy(x), torch.from_numpy(y)
        logits = model(xt)
        loss = F.cross_entropy(logits, yt, weight=weights)
        if cfg.dice_weight > 0:
            pm = torch.softmax(logits, 1)[:, SegClass.MARKING]
            gm = (yt == SegClass.MARKING).float()
            dice = 1.0 - (2 * (pm * gm).sum() + 1.0) / (pm.sum() + gm.sum() + 1.0)
            loss = loss + cfg.dice_weight * dice
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        lv = float(loss.detach())
        loss_ema = lv if loss_ema is None else 0.98 * loss_ema + 0.02 * lv
        if progress is not None:
            progress(step, cfg.max_steps, loss_ema)
        if step % 200 == 0:
            log(f"step {step}: loss {loss_ema:.3f}, lr {lr:.2g}, {time.monotonic() - t0:.0f} s")
    train_s = time.monotonic() - t0
    model.eval()
    pool.refresh()
    cm = np.zeros((len(SegClass),) * 2, dtype=np.int64)
    with torch.no_grad():
        for k in pool.val_idx:
            x = torch.from_numpy(pool.images([k]).astype(np.float32).transpose(0, 3, 1, 2) / 255.0)
            pred = model(x).argmax(1).numpy()[0]
            cm += confusion(pred, pool.labels([k])[0])
    val_iou = iou_from_confusion(cm)
    log(f"{step} steps in {train_s:.0f} s; validation IoU (model resolution): " + _fmt_iou(val_iou))
    size = pool.size
    export_onnx(model, Path(out), size)
    return {
        "steps": step,
        "train_seconds": round(train_s, 1),
        "params": int(n_params),
        "frames": int(len(pool.train_idx)),
        "val_frames": int(len(pool.val_idx)),
        "size": list(size),
        "val_iou_model_res": val_iou,
        "config": asdict(cfg),
        "data": [str(f) for f in folders],
        "appearances": sorted(pool.appearances),
    }


def export_onnx(model, out: Path, size: tuple[int, int]) -> None:
    """Export with the fixed I/O of :mod:`perception.cnn` at (W, H) ``size`` and check the file."""
    torch = _torch()
    from perception.cnn import OnnxSegmenter

    w, h = size
    model = model.eval()
    dummy = torch.rand(1, 3, h, w)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp.onnx")
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # the TorchScript exporter is what we want here
        torch.onnx.export(
            model,
            (dummy,),
            str(tmp),
            input_names=["image"],
            output_names=["logits"],
            opset_version=17,
            do_constant_folding=True,
            dynamo=False,
        )
    seg = OnnxSegmenter(tmp)
    with torch.no_grad():
        ref = model(dummy).numpy()[0]
    got = seg._sess.run(["logits"], {"image": dummy.numpy()})[0][0]
    if not np.allclose(ref, got, atol=1e-3, rtol=1e-3):
        raise RuntimeError(f"{out}: exported ONNX disagrees with torch (max |diff| {np.abs(ref - got).max():.3g})")
    tmp.replace(out)


def _fmt_iou(iou: dict[str, float]) -> str:
    return ", ".join(f"{k.lower()} {v:.3f}" for k, v in iou.items())


def evaluate_onnx(model_path: Path, folder: Path, threads: int = 1) -> dict:
    """Per-class IoU and mean latency [ms] of an ONNX segmenter on a dataset folder, at the folder's
    stored resolution (camera resolution for held-out sets), through :class:`perception.cnn.OnnxSegmenter`."""
    from perception.cnn import OnnxSegmenter

    seg = OnnxSegmenter(model_path, threads=threads)
    imgs, labs, meta = load_dataset(folder)
    cm = np.zeros((len(SegClass),) * 2, dtype=np.int64)
    times = []
    for img, lab in zip(imgs, labs):
        t = time.perf_counter()
        pred = seg.segment(img)
        times.append(time.perf_counter() - t)
        cm += confusion(pred, lab)
    return {"iou": iou_from_confusion(cm), "ms": 1000.0 * float(np.median(times)), "frames": len(imgs), "size": list(imgs.shape[2:0:-1])}


def write_model_card(path: Path, summary: dict, evals: dict[str, dict]) -> None:
    """Markdown model card: I/O, architecture, data, size, training time, IoU on held-out sets."""
    onnx_path = Path(summary.get("onnx", ""))
    size_kb = onnx_path.stat().st_size / 1024 if onnx_path.is_file() else float("nan")
    w, h = summary["size"]
    lines = [
        "# seg.onnx — line-marking CNN segmenter",
        "",
        "Trained in the twin by `spr train seg`; run by `perception.cnn.OnnxSegmenter` (onnxruntime, CPU).",
        "",
        "## I/O (fixed; a model trained on real images with the same I/O can replace this file)",
        "",
        f"- input `image`: float32 `[1, 3, {h}, {w}]`, RGB, values 0..1 (normalisation is inside the model)",
        f"- output `logits`: float32 `[1, 4, {h}, {w}]`, channels GROUND, MARKING, VEHICLE, OTHER",
        "- `OnnxSegmenter` resizes the camera image to the model size (area filter) and the logits back",
        "  (bilinear) when they differ from the camera's, then takes the arg-max.",
        "",
        "## Model",
        "",
        (f"- v3 (`fast`): U-Net at 1/2…1/16 of the input, channels {list(FAST_CHANNELS)}, 2×2 stride-2 first conv,"
         f" additive skips, sub-pixel 2×2 transposed-conv head (`sim.learn.train.build_fast_model`);"
         f" {summary['params']:,} parameters, file {size_kb:.0f} KiB"
         if summary["config"].get("arch") == "fast" else
         f"- v4 (`quarter`): U-Net at 1/4…1/32 of the input, channels {list(QUARTER_CHANNELS)}, 4×4 stride-4 first"
         f" conv, additive skips, {QUARTER_HIDDEN}-channel 1×1 layer and sub-pixel 4×4 transposed-conv head"
         f" (`sim.learn.train.build_quarter_model`); {summary['params']:,} parameters, file {size_kb:.0f} KiB"
         if summary["config"].get("arch") == "quarter" else
         f"- small U-Net, channels {list(CHANNELS)}, {summary['params']:,} parameters, file {size_kb:.0f} KiB"
         + (f"; v2: runs at half the input resolution (6×6 stride-2 first conv, sub-pixel 2×2 transposed-conv"
            f" head, {summary['config']['refine']}-channel correction branch)" if summary["config"].get("refine", 0) > 0 else "")),
        "",
        "## Data",
        "",
        f"- {summary['frames']} training + {summary['val_frames']} validation frames rendered by `spr dataset`"
        f" at {w}×{h}, appearances: {', '.join(summary['appearances'])}",
        f"- folders: {', '.join(summary['data'])}",
        "",
        "## Training",
        "",
        f"- {summary['steps']} steps, batch {summary['config']['batch']}, crops {summary['config']['crop']},"
        f" {summary['train_seconds'] / 60:.1f} min wall on {summary['config']['threads']} CPU threads"
        + (f", started from {summary['config']['init']}" if summary["config"].get("init") else ""),
        f"- loss: weighted cross-entropy {summary['config']['class_weights']} + {summary['config']['dice_weight']}"
        " × Dice(MARKING); AdamW, warm-up + cosine, peak lr "
        f"{summary['config']['lr']}",
        f"- validation IoU at model resolution: {_fmt_iou(summary['val_iou_model_res'])}",
        "",
        "## Held-out evaluation (fresh lots and poses, camera resolution, via OnnxSegmenter)",
        "",
        "| set | frames | size | ground | marking | vehicle | other | median ms (1 thread) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, ev in evals.items():
        i = ev["iou"]
        lines.append(
            f"| {name} | {ev['frames']} | {ev['size'][0]}×{ev['size'][1]} | {i['GROUND']:.3f} | {i['MARKING']:.3f} |"
            f" {i['VEHICLE']:.3f} | {i['OTHER']:.3f} | {ev['ms']:.1f} |"
        )
    lines.append("")
    path.write_text("\n".join(lines))
