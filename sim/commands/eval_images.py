"""``spr eval images``: any segmenter on a user's own (labelled) images: per-class IoU, precision and
recall, also within a boundary tolerance, the classes' shares, overlays as PNG. A table by default, one
JSON object on stdout with ``--json``."""

from __future__ import annotations

from pathlib import Path

import typer

from sim.streams import emit_json, machine_readable


def print_images(r: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    from sim.eval.report import fmt

    con = Console()
    con.print(
        f"spr eval images: {r['images']} images ({r['labelled']} labelled), segmenter {r['segmenter']}, "
        f"boundary tolerance {r['tolerance_px']} px"
    )
    if r["pooled"] is not None:
        t = Table(title="pooled over the labelled pixels (tol: within the tolerance)")
        for c in (
            "class",
            "IoU",
            "precision",
            "recall",
            "precision tol",
            "recall tol",
            "label share",
            "predicted share",
        ):
            t.add_column(c, justify="right")
        for name, v in r["pooled"]["classes"].items():
            t.add_row(
                name,
                *[
                    fmt(v[k])
                    for k in (
                        "iou",
                        "precision",
                        "recall",
                        "precision_tol",
                        "recall_tol",
                        "label_share",
                        "predicted_share",
                    )
                ],
            )
        con.print(t)
    t = Table(title="per image (marking IoU / precision tol / recall tol; unlabelled: predicted shares)")
    for c in ("image", "size", "label", "marking", "scores"):
        t.add_column(c)
    for row in r["per_image"]:
        if row["label"] == "none":
            s = row["predicted_share"]
            scores = ", ".join(f"{k} {fmt(v)}" for k, v in s.items())
            mark = "-"
        else:
            m = row["classes"]["marking"]
            mark = f"{fmt(m['iou'])} / {fmt(m['precision_tol'])} / {fmt(m['recall_tol'])}"
            scores = ", ".join(
                f"{k} IoU {fmt(v['iou'])}" for k, v in row["classes"].items() if k != "marking"
            )
        t.add_row(row["name"], f"{row['size'][0]}x{row['size'][1]}", row["label"], mark, scores)
    con.print(t)
    if any("overlay" in row for row in r["per_image"]):
        con.print(f"overlays: {Path(r['per_image'][0]['overlay']).parent}")


def register(cli) -> None:
    @cli.eval.command("images")
    @machine_readable()
    def eval_images(
        images: Path = typer.Option(..., "--images", help="folder of images (png, jpg, ...)"),
        labels: Path = typer.Option(
            None,
            "--labels",
            help="folder of labels: avm_dataset colours (white marking, blue free, red vehicle, green "
            "other, black ignore), index masks (0-3, 255 ignore) or 0/255 line masks",
        ),
        segmenter: str = typer.Option("cnn", "--segmenter", help="cnn | classical"),
        model: Path = typer.Option(None, "--model", help="ONNX segmenter (default assets/models/seg.onnx)"),
        tolerance: int = typer.Option(3, "--tolerance", min=0, max=50, help="[px] boundary tolerance"),
        threads: int = typer.Option(1, "--threads", min=1, help="onnxruntime threads"),
        out: Path = typer.Option(None, "--out", help="folder for the overlays (<image>_overlay.png)"),
        as_json: bool = typer.Option(False, "--json", help="print one JSON object"),
    ) -> None:
        """Score a segmenter on your own labelled images (and draw overlays)."""
        from robot.config import ConfigError
        from sim.cli import fail
        from sim.eval.images import evaluate_images, load_folder, make_segmenter
        from sim.runs.outputs import check_output_dir

        if segmenter not in ("cnn", "classical"):
            fail(f"--segmenter {segmenter!r}: expected cnn or classical")
        if model is not None and not model.is_file():
            fail(f"--model {model}: no such file")
        if model is not None and segmenter != "cnn":
            fail("--model needs --segmenter cnn")
        try:
            if out is not None:
                check_output_dir(out)
            items = load_folder(images, labels)
            seg = make_segmenter(segmenter, model, threads)
        except (ValueError, OSError, ConfigError) as err:
            fail(str(err))
        r = evaluate_images(items, seg, tolerance, out)
        r["segmenter"] = (
            segmenter if segmenter == "classical" else f"cnn ({model or 'assets/models/seg.onnx'})"
        )
        if as_json:
            emit_json(r)
        else:
            print_images(r)
