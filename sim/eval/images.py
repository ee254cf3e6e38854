"""Any segmenter scored on a user's own labelled images (real photographs, around-view frames).

A folder of images and, optionally, a folder of labels. An image ``NAME.ext`` (png, jpg, jpeg, bmp, tif)
takes the label file of the same stem, or the stem with ``_gt``, ``_label``, ``_labels``, ``_mask`` or
``_seg`` appended, in any of those formats; a folder of one image and one label pairs them whatever their
names. Labels come in three conventions, told apart by the file:

* **colour** (a three-channel file), the avm_dataset convention: white (255, 255, 255) painted marking,
  blue (0, 0, 255) free space (GROUND), red (255, 0, 0) vehicle, green (0, 255, 0) curb/other (OTHER),
  black (0, 0, 0) ignored; each pixel takes the nearest of these colours within :data:`COLOUR_TOLERANCE`
  (labels saved as JPEG), other colours are ignored;
* **index** (one channel, values 0–3 and 255): :class:`perception.types.SegClass` ids, 255 ignored;
* **lines** (one channel, only 0 and 255): a rough line mask: 255 marking, 0 anything else; only the
  marking scores are defined.

:func:`evaluate_images` runs the segmenter on every image and scores, pooled over all pixels that are not
ignored: per class IoU, precision and recall; the same with a boundary tolerance (a predicted pixel of a
class counts as right when a labelled pixel of that class lies within ``tolerance_px``, a labelled pixel
as found when a predicted one does: the scores of thin lines drawn a few pixels off); and each class's
share of the labelled and of the predicted pixels. Images without a label get the predicted shares only.
:func:`overlay` draws the image, the prediction and the label side by side in the colour convention.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from perception.types import SegClass

IGNORE = 255
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
LABEL_SUFFIXES = ("", "_gt", "_label", "_labels", "_mask", "_seg")
PALETTE: dict[int, tuple[int, int, int]] = {
    int(SegClass.MARKING): (255, 255, 255),
    int(SegClass.GROUND): (0, 0, 255),
    int(SegClass.VEHICLE): (255, 0, 0),
    int(SegClass.OTHER): (0, 255, 0),
    IGNORE: (0, 0, 0),
}
"""label value -> RGB of the colour convention"""
COLOUR_TOLERANCE = 80.0
"""[RGB units] largest distance of a label pixel to its palette colour"""
CLASSES = tuple(c.name.lower() for c in SegClass)


@dataclass(frozen=True, eq=False)
class LabelledImage:
    """One image: name (the file's stem), RGB (H,W,3) uint8, its label (H,W) uint8 of SegClass ids and
    :data:`IGNORE` or None, and the label's convention (``colour``, ``index``, ``lines`` or ``none``)."""

    name: str
    rgb: np.ndarray
    label: np.ndarray | None
    convention: str


def decode_label(raw: np.ndarray, where: str = "label") -> tuple[np.ndarray, str]:
    """(SegClass ids with IGNORE, convention) of a label file's pixels (OpenCV's channel order, BGR, for
    three channels); a one-channel file with values other than 0–3 and 255 is a ``ValueError``."""
    if raw.ndim == 3 and raw.shape[2] >= 3:
        rgb = raw[..., 2::-1].astype(np.float32)
        values = np.array(list(PALETTE), np.uint8)
        colours = np.array(list(PALETTE.values()), np.float32)
        d = np.linalg.norm(rgb[..., None, :] - colours[None, None], axis=3)
        lab = values[np.argmin(d, axis=2)]
        lab[d.min(axis=2) > COLOUR_TOLERANCE] = IGNORE
        return lab, "colour"
    lab = raw if raw.ndim == 2 else raw[..., 0]
    present = set(np.unique(lab).tolist())
    if present <= {0, 255} and 255 in present:
        out = np.zeros(lab.shape, np.uint8)
        out[lab == 255] = SegClass.MARKING
        return out, "lines"
    bad = present - {*range(len(SegClass)), IGNORE}
    if bad:
        raise ValueError(
            f"{where}: one-channel label with values {sorted(bad)[:5]}: expected class ids "
            f"0-{len(SegClass) - 1} and 255 (ignored), or a 0/255 line mask"
        )
    return lab.astype(np.uint8), "index"


def _images(folder: Path) -> list[Path]:
    if not folder.is_dir():
        raise ValueError(f"{folder}: not a folder")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS and p.is_file())
    if not files:
        raise ValueError(f"{folder}: no images ({', '.join(IMAGE_EXTENSIONS)})")
    return files


def _label_for(image: Path, labels: list[Path]) -> Path | None:
    by_stem = {p.stem: p for p in labels}
    for suffix in LABEL_SUFFIXES:
        if image.stem + suffix in by_stem:
            return by_stem[image.stem + suffix]
    return None


def load_folder(
    images: Path, labels: Path | None = None, require_labels: bool = False
) -> list[LabelledImage]:
    """The images of ``images`` with their labels from ``labels`` (see module doc); ``require_labels``:
    an image without a label is an error (else it is kept, unlabelled). A label of another size than its
    image is an error."""
    files = _images(Path(images))
    label_files = _images(Path(labels)) if labels is not None else []
    out = []
    for f in files:
        bgr = cv2.imread(str(f), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"{f}: cannot read the image")
        lf = _label_for(f, label_files)
        if lf is None and len(files) == 1 and len(label_files) == 1:
            lf = label_files[0]
        if lf is None:
            if require_labels:
                raise ValueError(
                    f"{f}: no label in {labels} (tried {', '.join(f.stem + s for s in LABEL_SUFFIXES)})"
                )
            out.append(LabelledImage(f.stem, bgr[..., ::-1].copy(), None, "none"))
            continue
        raw = cv2.imread(str(lf), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise ValueError(f"{lf}: cannot read the label")
        lab, conv = decode_label(raw, str(lf))
        if lab.shape != bgr.shape[:2]:
            raise ValueError(
                f"{lf}: label is {lab.shape[1]}x{lab.shape[0]}, "
                f"image {f.name} is {bgr.shape[1]}x{bgr.shape[0]}"
            )
        out.append(LabelledImage(f.stem, bgr[..., ::-1].copy(), lab, conv))
    return out


# ------------------------------------------------------------------------------------------ scoring
def _disk(r: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


class Score:
    """Pooled pixel counts of one segmenter over many images: exact and within a tolerance."""

    def __init__(self, tolerance_px: int = 3):
        n = len(SegClass)
        self.tolerance_px = int(tolerance_px)
        self.cm = np.zeros((n, n), np.int64)
        self.tol_pred_ok = np.zeros(n, np.int64)
        self.tol_gt_found = np.zeros(n, np.int64)
        self.lines_only = True

    def add(self, pred: np.ndarray, label: np.ndarray, convention: str) -> dict:
        """Add one image (prediction and label of the same size); returns that image's own scores."""
        n = len(SegClass)
        keep = label != IGNORE
        cm = np.bincount(label[keep].astype(np.int64) * n + pred[keep], minlength=n * n).reshape(n, n)
        k = (
            cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (1, 1))
            if self.tolerance_px <= 0
            else _disk(self.tolerance_px)
        )
        ok, found = np.zeros(n, np.int64), np.zeros(n, np.int64)
        for c in range(n):
            p = ((pred == c) & keep).astype(np.uint8)
            g = ((label == c) & keep).astype(np.uint8)
            ok[c] = int((p & cv2.dilate(g, k)).sum())
            found[c] = int((g & cv2.dilate(p, k)).sum())
        if convention != "lines":
            self.lines_only = False
        self.cm += cm
        self.tol_pred_ok += ok
        self.tol_gt_found += found
        return _scores(cm, ok, found, convention == "lines")

    def result(self) -> dict:
        return _scores(self.cm, self.tol_pred_ok, self.tol_gt_found, self.lines_only)


def _ratio(a, b) -> float | None:
    return round(float(a) / float(b), 4) if b else None


def _scores(cm: np.ndarray, ok: np.ndarray, found: np.ndarray, lines_only: bool) -> dict:
    tp = np.diag(cm)
    pred, gt = cm.sum(0), cm.sum(1)
    total = cm.sum()
    out: dict = {"pixels": int(total), "classes": {}}
    for c, name in enumerate(CLASSES):
        if lines_only and c != SegClass.MARKING:
            continue
        out["classes"][name] = {
            "iou": _ratio(tp[c], pred[c] + gt[c] - tp[c]),
            "precision": _ratio(tp[c], pred[c]),
            "recall": _ratio(tp[c], gt[c]),
            "precision_tol": _ratio(ok[c], pred[c]),
            "recall_tol": _ratio(found[c], gt[c]),
            "label_share": _ratio(gt[c], total),
            "predicted_share": _ratio(pred[c], total),
        }
    return out


def shares(pred: np.ndarray, label: np.ndarray | None = None) -> dict[str, float]:
    """Share of each class in the prediction (over the pixels the label does not ignore)."""
    keep = np.ones(pred.shape, bool) if label is None else label != IGNORE
    counts = np.bincount(pred[keep].ravel(), minlength=len(SegClass))[: len(SegClass)]
    return {name: round(float(counts[c]) / max(1, int(keep.sum())), 4) for c, name in enumerate(CLASSES)}


# ------------------------------------------------------------------------------------------ overlays
def colourise(label: np.ndarray) -> np.ndarray:
    """(H,W,3) uint8 RGB of a label/prediction in the colour convention."""
    lut = np.zeros((256, 3), np.uint8)
    for v, rgb in PALETTE.items():
        lut[v] = rgb
    return lut[label]


def overlay(
    rgb: np.ndarray, pred: np.ndarray, label: np.ndarray | None = None, alpha: float = 0.55
) -> np.ndarray:
    """(H, 2W or 3W, 3) uint8 RGB: the image | the prediction over it | the label over it (when given)."""
    panels = [rgb]
    for lab in (pred, label):
        if lab is None:
            continue
        col = colourise(lab).astype(np.float32)
        panels.append(np.clip((1 - alpha) * rgb.astype(np.float32) + alpha * col, 0, 255).astype(np.uint8))
    return np.hstack(panels)


# ------------------------------------------------------------------------------------------ evaluation
def make_segmenter(kind: str, model: str | Path | None = None, threads: int = 1):
    """``cnn`` (``model``, default the shipped ``assets/models/seg.onnx``) or ``classical``."""
    if kind == "classical":
        from perception.segmentation import ClassicalSegmenter

        return ClassicalSegmenter()
    if kind != "cnn":
        raise ValueError(f"segmenter {kind!r}: expected cnn or classical")
    from perception.cnn import OnnxSegmenter
    from robot.stack import DEFAULT_MODEL

    return OnnxSegmenter(model or DEFAULT_MODEL, threads=threads)


def evaluate_images(
    items: list[LabelledImage],
    segmenter,
    tolerance_px: int = 3,
    out: Path | None = None,
    progress=None,
) -> dict:
    """Run ``segmenter`` on every image and score it (module doc); with ``out``, write
    ``<name>_overlay.png`` for each image there. Returns one JSON-ready dict."""
    from sim.runs.outputs import atomic_write_bytes

    pooled = Score(tolerance_px)
    rows = []
    for k, it in enumerate(items):
        pred = segmenter.segment(it.rgb)
        row: dict = {
            "name": it.name,
            "size": [int(it.rgb.shape[1]), int(it.rgb.shape[0])],
            "label": it.convention,
        }
        if it.label is not None:
            row.update(pooled.add(pred, it.label, it.convention))
        else:
            row["predicted_share"] = shares(pred)
        if out is not None:
            png = overlay(it.rgb, pred, it.label)
            ok, buf = cv2.imencode(".png", png[..., ::-1])
            if not ok:
                raise RuntimeError(f"PNG encoding of the overlay of {it.name} failed")
            row["overlay"] = str(atomic_write_bytes(Path(out) / f"{it.name}_overlay.png", buf.tobytes()))
        rows.append(row)
        if progress is not None:
            progress(k + 1, len(items))
    labelled = [r for r in rows if r["label"] != "none"]
    return {
        "images": len(rows),
        "labelled": len(labelled),
        "tolerance_px": int(tolerance_px),
        "pooled": pooled.result() if labelled else None,
        "per_image": rows,
    }
