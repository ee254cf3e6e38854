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

torch is imported lazily: without it every entry point fails with the install hint."""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from perception.types import SegClass
from sim.eval.metrics import class_iou, confusion_matrix
from sim.learn.export import _fmt_iou, export_onnx
from sim.learn.nets import (
    _FAST_MULTIPLE,
    ARCHS,
    REFINE,
    _torch,
    build_fast_model,
    build_model,
    build_quarter_model,
    load_onnx_weights,
    load_v1_weights,
)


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

    crop: tuple[int, int] = (256, 192)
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
                        raise ValueError(
                            f"{folder}: frame size {size[0]}x{size[1]} must be a multiple of {self.multiple}"
                        )
                    self.size = size
                elif size != self.size:
                    raise ValueError(f"{folder}: frame size {size} differs from {self.size}")
                self.seen[fi].add(f["image"])
                (self.val_idx if self.every and k % self.every == self.every - 1 else self.train_idx).append(
                    len(self._img)
                )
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
    x += rng.normal(0.0, 0.01, x.shape).astype(np.float32) * rng.uniform(0, 2, (n, 1, 1, 1)).astype(
        np.float32
    )
    return np.clip(x, 0.0, 1.0).transpose(0, 3, 1, 2).copy(), y.copy()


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
    log(
        f"training on {len(pool.train_idx)} frames ({pool.size[0]}x{pool.size[1]}),"
        f" validating on {len(pool.val_idx)}"
    )

    model = {"fast": build_fast_model, "quarter": build_quarter_model}.get(
        cfg.arch, lambda: build_model(refine=cfg.refine)
    )()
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
        lr = cfg.lr * (
            prog / 0.05 if prog < 0.05 else 0.02 + 0.98 * 0.5 * (1 + np.cos(np.pi * (prog - 0.05) / 0.95))
        )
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
            cm += confusion_matrix(pred, pool.labels([k])[0])
    val_iou = class_iou(cm)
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
