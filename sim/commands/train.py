"""``spr train seg``: train the CNN segmenter on ``spr dataset`` folders and export ONNX (extra ``train``)."""

from __future__ import annotations

from pathlib import Path

import typer


def register(cli) -> None:
    @cli.train.command("seg")
    def seg(
        data: list[Path] = typer.Option(..., "--data", help="dataset folder(s) written by `spr dataset`"),
        out: Path = typer.Option(..., "--out", help="ONNX file to write (fixed I/O, see perception/cnn.py)"),
        minutes: float = typer.Option(20.0, "--minutes", min=0.1, help="wall-clock training budget [min]"),
        steps: int = typer.Option(4000, "--steps", min=1, help="maximum optimiser steps"),
        threads: int = typer.Option(1, "--threads", min=1, help="torch CPU threads"),
        seed: int = typer.Option(0, "--seed"),
        eval_dirs: list[Path] = typer.Option(
            [], "--eval", help="held-out dataset folder(s) to score the ONNX model on"
        ),
        card: Path = typer.Option(None, "--card", help="write a model card (Markdown) here"),
        crop: str = typer.Option("256x192", "--crop", help="training crop WxH [px] of the stored frames"),
        lr: float = typer.Option(4e-3, "--lr", min=1e-6, help="peak learning rate"),
        init: Path = typer.Option(
            None,
            "--init",
            help=".onnx whose weights start the model (same architecture: continue; v1: start v2)",
        ),
        arch: str = typer.Option(
            "unet", "--arch", help="unet (v1/v2, see --refine), fast (v3) or quarter (v4)"
        ),
        refine: int = typer.Option(
            16, "--refine", min=0, help="v2 sub-pixel branch channels (0: the v1 net)"
        ),
        real: list[Path] = typer.Option(
            [], "--real", help="folder of labelled images (images/, labels/; see `spr eval images`) to mix in"
        ),
        real_share: float = typer.Option(0.25, "--real-share", min=0.0, max=1.0, help="share of each batch"),
        scale: str = typer.Option("1,1", "--scale", help="crop scale range LO,HI (e.g. 0.6,1.6)"),
    ) -> None:
        """Train the small U-Net segmenter, export it to ONNX, optionally score it and write a model card."""
        from sim.cli import fail

        try:
            from sim.learn import export as train_export
            from sim.learn import nets as train_nets
            from sim.learn import train as train_seg

            train_nets._torch()
        except ImportError as err:
            fail(str(err))
        for d in [*data, *eval_dirs]:
            if not (d / "meta.json").is_file():
                fail(f"{d}: not an `spr dataset` folder (no meta.json)")
        if out.suffix != ".onnx":
            fail(f"--out {out}: expected a .onnx file name")
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        try:
            cw, ch = (int(v) for v in crop.lower().split("x"))
        except ValueError:
            fail(f"--crop {crop!r}: expected WxH, e.g. 256x192")
        if init is not None and not init.is_file():
            fail(f"--init {init}: no such file")
        for d in real:
            if not ((d / "images").is_dir() and (d / "labels").is_dir()):
                fail(f"--real {d}: expected a folder with images/ and labels/")
        try:
            scale_range = tuple(float(v) for v in scale.split(","))
            if len(scale_range) != 2:
                raise ValueError
        except ValueError:
            fail(f"--scale {scale!r}: expected LO,HI, e.g. 0.6,1.6")
        if arch not in train_seg.ARCHS:
            fail(f"--arch {arch!r}: expected one of {', '.join(train_seg.ARCHS)}")
        try:
            cfg = train_seg.TrainConfig(
                max_steps=steps,
                budget_s=minutes * 60.0,
                threads=threads,
                seed=seed,
                crop=(cw, ch),
                lr=lr,
                refine=refine,
                init=str(init) if init else None,
                arch=arch,
                scale_range=scale_range,
                real=tuple(str(d) for d in real),
                real_share=real_share,
            )
        except ValueError as err:
            fail(str(err))
        with Progress(
            TextColumn("training"),
            BarColumn(),
            TextColumn("{task.completed}/{task.total} steps"),
            TextColumn("loss {task.fields[loss]:.3f}"),
            TimeElapsedColumn(),
            transient=False,
        ) as bar:
            task = bar.add_task("train", total=steps, loss=float("nan"))

            def progress(step, total, loss):
                bar.update(task, completed=step, loss=loss)

            summary = train_seg.train(data, out, cfg, progress=progress, log=bar.console.print)
        summary["onnx"] = str(out)
        typer.echo(f"wrote {out} ({out.stat().st_size / 1024:.0f} KiB, {summary['params']:,} parameters)")
        evals = {}
        for d in eval_dirs:
            ev = train_export.evaluate_onnx(out, d)
            evals[d.name] = ev
            typer.echo(f"{d}: IoU " + train_export._fmt_iou(ev["iou"]) + f"; {ev['ms']:.1f} ms/frame")
        if card is not None:
            train_export.write_model_card(card, summary, evals)
            typer.echo(f"wrote {card}")
