"""``spr eval perception`` (segmentation IoU, line recall / endpoint error, vehicle footprint errors,
per-stage latency on held-out rendered frames) and ``spr eval ipm-pitch`` (IPM pitch sensitivity, with a
plot). Tables by default, one JSON object on stdout with ``--json`` (DESIGN.md §13)."""

from __future__ import annotations

from pathlib import Path

import typer

from sim.streams import emit_json, machine_readable


def _progress(label: str, frames: int, quiet: bool):
    """Progress on stderr (so ``--json`` stdout stays one object)."""
    from sim.progress import Progress

    return Progress(label, frames, unit="frames", quiet=quiet)


def print_perception(r: dict) -> None:
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    from sim.eval.report import fmt

    con = Console()
    ok = {k: v for k, v in r["segmenters"].items() if v.get("status") == "ok"}
    head = (
        f"spr eval perception: {r['frames']} frames ({r['resolution']}, cameras "
        f"{', '.join(r['cameras'])}), appearance {r['appearance']}, seed {r['seed']}; "
        f"{r['visible_markings']} fully visible markings, "
        f"{r['visible_vehicles']} visible vehicles within {r['rules']['visible_range_m']} m"
    )
    con.print(head)
    for k, v in r["segmenters"].items():
        if v.get("status") != "ok":
            con.print(f"[yellow]{k}: {v['status']}[/yellow]")
    t = Table(title="segmentation IoU (pooled over pixels)")
    t.add_column("segmenter")
    classes = list(next(iter(ok.values()))["iou"]) if ok else []
    for c in classes:
        t.add_column(c, justify="right")
    for k, v in ok.items():
        t.add_row(k, *[fmt(v["iou"][c]) for c in classes])
    con.print(t)
    t = Table(title="line detection vs fully visible GT markings (DESIGN §12)")
    for c in (
        "segmenter",
        "visible",
        "recovered",
        "recall (length)",
        "precision",
        "endpoint med [m]",
        "p95 [m]",
        "incl. view cut med / p95 [m]",
    ):
        t.add_column(escape(c), justify="right")
    for k, v in ok.items():
        L = v["lines"]
        e, cut = L["endpoint_error_m"], L["endpoint_error_incl_view_cut_m"]
        t.add_row(
            k,
            str(L["gt_visible"]),
            str(L["recovered"]),
            fmt(L["recall"]),
            fmt(L["precision"]),
            fmt(e["median"]),
            fmt(e["p95"]),
            f"{fmt(cut['median'])} / {fmt(cut['p95'])}",
        )
    con.print(t)
    t = Table(title="vehicle footprints vs visible GT vehicles (median / p95)")
    for c in (
        "segmenter",
        "source",
        "visible",
        "matched",
        "detections",
        "unmatched",
        "centre [m]",
        "heading [deg]",
        "length [m]",
        "width [m]",
    ):
        t.add_column(escape(c), justify="right")
    for k, v in ok.items():
        for src, s in v["vehicles"].items():

            def mp(x, d=2):
                from sim.eval.report import fmt

                return f"{fmt(x['median'], d)} / {fmt(x['p95'], d)}"

            t.add_row(
                k,
                src,
                str(s["gt_visible"]),
                str(s["matched"]),
                str(s["detections"]),
                str(s["unmatched_detections"]),
                mp(s["centre_error_m"]),
                mp(s["heading_error_deg"], 1),
                mp(s["length_error_m"]),
                mp(s["width_error_m"]),
            )
    con.print(t)
    t = Table(title=escape("per-stage latency [ms] (median / p95)"))
    t.add_column("stage")
    for k in ok:
        t.add_column(k, justify="right")
    stages = list(next(iter(ok.values()))["latency_ms"]) if ok else []
    for st in stages:
        t.add_row(
            st,
            *[
                f"{fmt(v['latency_ms'][st]['median'], 2)} / {fmt(v['latency_ms'][st]['p95'], 2)}"
                for v in ok.values()
            ],
        )
    con.print(t)


def print_pitch(r: dict, png: Path | None) -> None:
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    from sim.eval.report import fmt

    con = Console()
    cam = r["camera"]
    con.print(
        f"spr eval ipm-pitch: camera {cam['name']} h = {cam['height_m']} m, "
        f"pitch {cam['pitch_deg']} deg, "
        f"{cam['resolution']}; rendered: {r['frames']} frames, segmenter {r['segmenter']}"
    )
    for part, title in (
        ("analytic", "analytic error [m] (centre column, project true / back-project offset)"),
        ("rendered", "rendered error [m] (median per distance bin; pipeline IPM with the offset)"),
    ):
        t = Table(title=escape(title))
        t.add_column(escape("offset [deg]"))
        for d in r["distances_m"]:
            t.add_column(f"{d:g} m", justify="right")
        for o, row in r[part].items():
            vals = row["centre"] if part == "analytic" else row["median"]
            t.add_row(o, *[fmt(v) for v in vals])
        con.print(t)
    if png is not None:
        con.print(f"plot: {png}")


def register(cli) -> None:
    @cli.eval.command("perception")
    @machine_readable()
    def eval_perception(
        appearance: str = typer.Option("default", "--appearance", help="default | hard"),
        frames: int = typer.Option(60, "--frames", min=1, help="camera images to score"),
        seed: int = typer.Option(0, "--seed", help="held-out lot seeds are drawn from this"),
        frames_per_lot: int = typer.Option(10, "--frames-per-lot", min=1),
        model: str = typer.Option("", "--model", help="ONNX segmenter; empty = assets/models/seg.onnx"),
        threads: int = typer.Option(1, "--threads", min=1, help="onnxruntime threads"),
        as_json: bool = typer.Option(False, "--json", help="print one JSON object"),
        quiet: bool = typer.Option(False, "--quiet", help="no progress output"),
    ) -> None:
        """Score segmentation, line detection and vehicle footprints against ground truth."""
        from sim.cli import fail
        from sim.eval.frames import APPEARANCES, EvalSpec
        from sim.eval.perception import evaluate

        if appearance not in APPEARANCES:
            fail(f"--appearance {appearance!r}: expected one of {', '.join(APPEARANCES)}")
        if model and not Path(model).is_file():
            fail(f"--model {model}: no such file")
        spec = EvalSpec(
            frames=frames,
            appearance=appearance,
            seed=seed,
            frames_per_lot=frames_per_lot,
            model=model,
            threads=threads,
        )
        with _progress("spr eval perception:", frames, quiet) as bar:
            try:
                r = evaluate(spec, progress=lambda k, n: bar.update(k, total=n))
            except ValueError as err:  # e.g. an unreadable ONNX model
                fail(str(err))
        if as_json:
            emit_json(r)
        else:
            print_perception(r)

    @cli.eval.command("ipm-pitch")
    @machine_readable()
    def eval_ipm_pitch(
        frames: int = typer.Option(20, "--frames", min=1, help="rendered camera images"),
        seed: int = typer.Option(0, "--seed"),
        max_offset: float = typer.Option(3.0, "--max-offset", min=0.1, max=10.0, help="[deg] offsets -X..+X"),
        segmenter: str = typer.Option("classical", "--segmenter", help="classical | cnn | gt (label mask)"),
        out: Path = typer.Option(Path("ipm_pitch.png"), "--out", help="plot PNG"),
        as_json: bool = typer.Option(False, "--json", help="print one JSON object"),
        quiet: bool = typer.Option(False, "--quiet", help="no progress output"),
    ) -> None:
        """Marking position error vs camera pitch offset and distance (analytic and rendered), with a plot."""
        from sim.cli import fail
        from sim.eval.ipm_pitch import PitchSpec, ipm_pitch, plot_ipm_pitch

        if segmenter not in ("classical", "cnn", "gt"):
            fail(f"--segmenter {segmenter!r}: expected classical, cnn or gt")
        m = max_offset
        offsets = tuple(sorted({-m, -2 * m / 3, -m / 3, -m / 6, 0.0, m / 6, m / 3, 2 * m / 3, m}))
        spec = PitchSpec(
            offsets_deg=tuple(round(o, 3) for o in offsets), frames=frames, seed=seed, segmenter=segmenter
        )
        with _progress("spr eval ipm-pitch:", frames, quiet) as bar:
            try:
                r = ipm_pitch(spec, progress=lambda k, n: bar.update(k, total=n))
            except ValueError as err:
                fail(str(err))
        out.parent.mkdir(parents=True, exist_ok=True)
        plot_ipm_pitch(r, out)
        r["plot"] = str(out)
        if as_json:
            emit_json(r)
        else:
            print_pitch(r, out)
