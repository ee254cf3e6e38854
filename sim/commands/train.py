"""``spr train seg``: train the CNN segmenter on ``spr dataset`` folders and export ONNX (extra ``train``).

The options that are training settings (``--steps``, ``--minutes``, ``--crop``, ``--arch``, ...) default to
:class:`sim.learn.train.TrainConfig`'s: an option left out is not passed on, and ``--help`` shows them
as "(TrainConfig)"."""

from __future__ import annotations

from pathlib import Path

import typer

FROM_CONFIG = "TrainConfig"  # what --help shows as the default of a training setting


def register(cli) -> None:
    @cli.train.command("seg")
    def seg(
        data: list[Path] = typer.Option(..., "--data", help="dataset folder(s) written by `spr dataset`"),
        out: Path = typer.Option(..., "--out", help="ONNX file to write (fixed I/O, see perception/cnn.py)"),
        minutes: float | None = typer.Option(
            None, "--minutes", show_default=FROM_CONFIG, min=0.1, help="wall-clock training budget [min]"
        ),
        steps: int | None = typer.Option(
            None, "--steps", show_default=FROM_CONFIG, min=1, help="maximum optimiser steps"
        ),
        threads: int | None = typer.Option(
            None, "--threads", show_default=FROM_CONFIG, min=1, help="torch CPU threads"
        ),
        seed: int | None = typer.Option(
            None, "--seed", show_default=FROM_CONFIG, help="training seed (crops, order, init)"
        ),
        eval_dirs: list[Path] = typer.Option(
            [], "--eval", help="held-out dataset folder(s) to score the ONNX model on"
        ),
        card: Path = typer.Option(None, "--card", help="write a model card (Markdown) here"),
        crop: str | None = typer.Option(
            None, "--crop", show_default=FROM_CONFIG, help="training crop WxH [px] of the stored frames"
        ),
        lr: float | None = typer.Option(
            None, "--lr", show_default=FROM_CONFIG, min=1e-6, help="peak learning rate"
        ),
        init: Path = typer.Option(
            None,
            "--init",
            help=".onnx whose weights start the model (same architecture: continue; v1: start v2)",
        ),
        arch: str | None = typer.Option(
            None,
            "--arch",
            show_default=FROM_CONFIG,
            help="unet (v1/v2, see --refine), fast (v3) or quarter (v4)",
        ),
        refine: int | None = typer.Option(
            None,
            "--refine",
            show_default=FROM_CONFIG,
            min=0,
            help="v2 sub-pixel branch channels (0: the v1 net)",
        ),
        quiet: bool = typer.Option(False, "--quiet", help="no progress output"),
    ) -> None:
        """Train the small U-Net segmenter, export it to ONNX, optionally score it and write a model card."""
        from sim.cli import fail

        try:
            from sim.learn import export, train
            from sim.learn.nets import ARCHS, _torch

            _torch()
        except ImportError as err:
            fail(str(err))
        for d in [*data, *eval_dirs]:
            if not (d / "meta.json").is_file():
                fail(f"{d}: not an `spr dataset` folder (no meta.json)")
        if out.suffix != ".onnx":
            fail(f"--out {out}: expected a .onnx file name")
        from sim.progress import Progress

        given: dict = {
            "max_steps": steps,
            "budget_s": None if minutes is None else minutes * 60.0,
            "threads": threads,
            "seed": seed,
            "lr": lr,
            "refine": refine,
            "init": str(init) if init else None,
            "arch": arch,
        }
        if crop is not None:
            try:
                cw, ch = (int(v) for v in crop.lower().split("x"))
            except ValueError:
                fail(f"--crop {crop!r}: expected WxH, e.g. 256x192")
            given["crop"] = (cw, ch)
        if init is not None and not init.is_file():
            fail(f"--init {init}: no such file")
        if arch is not None and arch not in ARCHS:
            fail(f"--arch {arch!r}: expected one of {', '.join(ARCHS)}")
        cfg = train.TrainConfig(**{k: v for k, v in given.items() if v is not None})
        with Progress("spr train seg:", cfg.max_steps, unit="steps", quiet=quiet) as bar:

            def progress(step, total, loss):
                bar.update(step, total=total, note=f"loss {loss:.3f}")

            summary = train.train(data, out, cfg, progress=progress, log=bar.print)
        summary["onnx"] = str(out)
        typer.echo(f"wrote {out} ({out.stat().st_size / 1024:.0f} KiB, {summary['params']:,} parameters)")
        evals = {}
        for d in eval_dirs:
            ev = export.evaluate_onnx(out, d)
            evals[d.name] = ev
            typer.echo(f"{d}: IoU " + export._fmt_iou(ev["iou"]) + f"; {ev['ms']:.1f} ms/frame")
        if card is not None:
            export.write_model_card(card, summary, evals)
            typer.echo(f"wrote {card}")
