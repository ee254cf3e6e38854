"""``spr eval localisation``: the stack's localisation on a log against the log's own GNSS fixes, held out
from the estimator (:mod:`sim.eval.localisation`). A table by default, one JSON object on stdout with
``--json``; ``--out`` receives ``localisation.json`` and ``localisation.png``."""

from __future__ import annotations

from pathlib import Path

import typer

from sim.streams import emit_json, machine_readable


def _print(r: dict) -> None:
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    from sim.eval.report import fmt

    con = Console()
    w = r["gnss_withheld"]
    con.print(f"spr eval localisation: {r['log']} with {r['config']}; {r['fixes']} GNSS fixes")
    t = Table(title="the estimate against the log's GNSS fixes")
    for c in ("run", "fixes scored", "RMS [m]", "p95 [m]", "max [m]", "per 100 m [m]"):
        t.add_column(escape(c), justify="right")
    fit = w["rigid_fit"]
    if fit is not None:
        t.add_row(
            "GNSS withheld, rigid 2D fit",
            str(fit["n"]),
            fmt(fit["rms_m"]),
            fmt(fit["p95_m"]),
            fmt(fit["max_m"]),
            fmt(fit["per_100m_m"]),
        )
    h = r["held_out"]
    if h is not None:
        t.add_row(
            f"every {r['holdout_every']}th held out, {h['fused']} fused",
            str(h["n"]),
            fmt(h["rms_m"]),
            fmt(h["p95_m"]),
            fmt(h["max_m"]),
            "",
        )
    if fit is None and h is None:
        con.print("no GNSS fixes in the log: path length and end pose only")
    else:
        con.print(t)
    ratio = w["path_over_odometry"]
    track = w["odometry_track_length_m"]
    e = w["end_pose"]
    con.print(
        f"path length {w['path_length_m']:.1f} m (GNSS withheld) against odometry distance "
        f"{w['odometry_distance_m']:.1f} m: {fmt(ratio, 3)}"
        + ("" if track is None else f"; the odometry's own track {track:.1f} m")
    )
    con.print(f"end pose (GNSS withheld): x {e['x']:.2f} m, y {e['y']:.2f} m, yaw {e['yaw_deg']:.1f}°")


def register(cli) -> None:
    @cli.eval.command("localisation")
    @machine_readable()
    def localisation(
        config: Path = typer.Option(..., "--config", help="robot.toml with the log's topic map and mounts"),
        log: Path = typer.Option(..., "--log", help="the log (rosbag1 .bag, rosbag2 folder / MCAP)"),
        holdout_every: int = typer.Option(
            5, "--holdout-every", min=2, help="hold out every k-th GNSS fix, fuse the others"
        ),
        out: Path | None = typer.Option(None, "--out", help="folder for localisation.json and .png"),
        as_json: bool = typer.Option(False, "--json", help="one JSON object on stdout"),
        quiet: bool = typer.Option(False, "--quiet", help="no progress output"),
    ) -> None:
        """Replay a log with its GNSS fixes withheld (all of them, then every k-th) and score the estimate
        against them: RMS after a rigid 2D fit, RMS to the held-out fixes, path length against odometry."""
        import json

        from sim.eval.localisation import evaluate_log, plot
        from sim.runs.outputs import atomic_write_text, check_output_dir, output_dir

        if out is not None:
            check_output_dir(out)
        progress = None if quiet else (lambda t: typer.echo(f"\r t = {t:7.1f} s", nl=False, err=True))
        result, arrays = evaluate_log(config, log, holdout_every, progress)
        if not quiet:
            typer.echo("", err=True)
        if out is not None:
            with output_dir(out) as tmp:
                atomic_write_text(tmp / "localisation.json", json.dumps(result, indent=2, default=str) + "\n")
                plot(tmp / "localisation.png", result, arrays)
        if as_json:
            emit_json(result)
        else:
            _print(result)
