"""``spr dataset``: render RGB + label pairs from randomised lots and poses for segmentation training."""

from __future__ import annotations

from pathlib import Path

import typer


def _size(text: str) -> tuple[int, int] | None:
    if text == "camera":
        return None
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise typer.BadParameter(f"expected WxH (e.g. 320x240) or 'camera', got {text!r}") from None
    if w < 8 or h < 8 or w % 8 or h % 8:
        raise typer.BadParameter(f"W and H must be multiples of 8 and >= 8, got {text!r}")
    return (w, h)


def register(cli) -> None:
    @cli.app.command("dataset")
    def dataset(
        frames: int = typer.Option(..., "--frames", min=1, help="number of image/label pairs"),
        out: Path = typer.Option(..., "--out", help="output folder (images/, labels/, meta.json)"),
        appearance: str = typer.Option(
            "mixed", "--appearance", help="default | hard | mixed (alternate per lot)"
        ),
        size: str = typer.Option(
            "camera",
            "--size",
            help="stored WxH, or 'camera' for full size (the CNN trains on camera-size crops)",
        ),
        seed: int = typer.Option(0, "--seed"),
        frames_per_lot: int = typer.Option(
            20, "--frames-per-lot", min=1, help="frames rendered per generated lot"
        ),
        cameras: str = typer.Option(
            "front",
            "--cameras",
            help="front (robot config camera) | patrol (scenario left/right pair, poses along the route) "
            "| all",
        ),
        quiet: bool = typer.Option(False, "--quiet", help="no progress output"),
    ) -> None:
        """Render segmentation training pairs (plates blurred before writing)."""
        from sim.cli import fail
        from sim.learn.dataset import APPEARANCES, CAMERA_SETS, DatasetSpec, generate

        if appearance not in APPEARANCES:
            fail(f"--appearance {appearance!r}: expected one of {', '.join(APPEARANCES)}")
        if cameras not in CAMERA_SETS:
            fail(f"--cameras {cameras!r}: expected one of {', '.join(CAMERA_SETS)}")
        if (out / "meta.json").exists():
            fail(f"{out}: already holds a dataset (meta.json); choose another --out")
        spec = DatasetSpec(
            frames=frames,
            appearance=appearance,
            size=_size(size),
            seed=seed,
            frames_per_lot=frames_per_lot,
            cameras=cameras,
        )
        from sim.progress import Progress

        with Progress("spr dataset: rendering", frames, unit="frames", quiet=quiet) as bar:
            meta = generate(spec, out, progress=lambda k, n: bar.update(k, total=n))
        share = ", ".join(f"{k.lower()} {v:.3f}" for k, v in meta["class_share"].items())
        pd = meta["plate_detector"]
        typer.echo(
            f"wrote {len(meta['frames'])} frames from {meta['lots']} lots to {out}; pixel share: {share}"
        )
        if pd["recall"] is not None:
            typer.echo(
                f"plate detector vs known plates: recall {pd['recall']:.2f}, precision "
                f"{pd['precision'] if pd['precision'] is None else round(pd['precision'], 2)}; "
                "known plate boxes are always blurred"
            )
