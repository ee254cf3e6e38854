"""A trained segmenter to ONNX: the export, its scores on held-out frames and the model card."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from perception.types import SegClass
from sim.eval.metrics import class_iou, confusion_matrix
from sim.learn.dataset import load_dataset
from sim.learn.nets import CHANNELS, FAST_CHANNELS, QUARTER_CHANNELS, QUARTER_HIDDEN, _torch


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
        raise RuntimeError(
            f"{out}: exported ONNX disagrees with torch (max |diff| {np.abs(ref - got).max():.3g})"
        )
    tmp.replace(out)


def _fmt(v: float | None) -> str:
    return "-" if v is None else f"{v:.3f}"


def _fmt_iou(iou: dict[str, float | None]) -> str:
    return ", ".join(f"{k} {v:.3f}" if v is not None else f"{k} -" for k, v in iou.items())


def evaluate_onnx(model_path: Path, folder: Path, threads: int = 1) -> dict:
    """Per-class IoU and mean latency [ms] of an ONNX segmenter on a dataset folder, at the folder's
    stored resolution (camera resolution for held-out sets), through :class:`perception.cnn.OnnxSegmenter`."""
    from perception.cnn import OnnxSegmenter

    seg = OnnxSegmenter(model_path, threads=threads)
    imgs, labs, _meta = load_dataset(folder)
    cm = np.zeros((len(SegClass),) * 2, dtype=np.int64)
    times = []
    for img, lab in zip(imgs, labs):
        t = time.perf_counter()
        pred = seg.segment(img)
        times.append(time.perf_counter() - t)
        cm += confusion_matrix(pred, lab)
    return {
        "iou": class_iou(cm),
        "ms": 1000.0 * float(np.median(times)),
        "frames": len(imgs),
        "size": list(imgs.shape[2:0:-1]),
    }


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
        (
            f"- `fast`: U-Net at 1/2…1/16 of the input, channels {list(FAST_CHANNELS)},"
            " 2×2 stride-2 first conv,"
            f" additive skips, sub-pixel 2×2 transposed-conv head (`sim.learn.train.build_fast_model`);"
            f" {summary['params']:,} parameters, file {size_kb:.0f} KiB"
            if summary["config"].get("arch") == "fast"
            else f"- `quarter`: U-Net at 1/4…1/32 of the input, channels {list(QUARTER_CHANNELS)},"
            f" 4×4 stride-4 first conv, additive skips, {QUARTER_HIDDEN}-channel 1×1 layer and sub-pixel"
            " 4×4 transposed-conv head (`sim.learn.train.build_quarter_model`);"
            f" {summary['params']:,} parameters, file {size_kb:.0f} KiB"
            if summary["config"].get("arch") == "quarter"
            else f"- small U-Net, channels {list(CHANNELS)}, {summary['params']:,} parameters,"
            f" file {size_kb:.0f} KiB"
            + (
                "; runs at half the input resolution (6×6 stride-2 first conv, sub-pixel 2×2"
                f" transposed-conv head, {summary['config']['refine']}-channel correction branch)"
                if summary["config"].get("refine", 0) > 0
                else ""
            )
        ),
        "",
        "## Data",
        "",
        f"- {summary['frames']} training + {summary['val_frames']} validation frames"
        " rendered by `spr dataset`"
        f" at {w}×{h}, appearances: {', '.join(summary['appearances'])}",
        f"- folders: {', '.join(summary['data'])}",
        "",
        "## Training",
        "",
        f"- {summary['steps']} steps, batch {summary['config']['batch']}, crops {summary['config']['crop']},"
        f" {summary['train_seconds'] / 60:.1f} min wall on {summary['config']['threads']} CPU threads"
        + (f", started from {summary['config']['init']}" if summary["config"].get("init") else ""),
        f"- loss: weighted cross-entropy {summary['config']['class_weights']}"
        f" + {summary['config']['dice_weight']}"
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
            f"| {name} | {ev['frames']} | {ev['size'][0]}×{ev['size'][1]} | {_fmt(i['ground'])}"
            f" | {_fmt(i['marking'])} |"
            f" {_fmt(i['vehicle'])} | {_fmt(i['other'])} | {ev['ms']:.1f} |"
        )
    lines.append("")
    path.write_text("\n".join(lines))
