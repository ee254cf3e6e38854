"""``spr faults matrix``: every fault of the fault matrix (a sweep file, the shipped one by default) run
once, and the table of what the robot made of each (:mod:`sim.runs.faults`)."""

from __future__ import annotations

from pathlib import Path

import typer


def register(cli) -> None:
    @cli.faults.command("matrix")
    def matrix(
        file: Path | None = typer.Argument(
            None, help="fault sweep file (default: scenarios/sweeps/fault_matrix.toml, on the tiny lot)"
        ),
        out: Path = typer.Option(Path("out/faults"), "--out", help="results folder (re-run to resume)"),
        workers: int | None = typer.Option(
            None, "--workers", min=1, max=4096, help="parallel runs (default: CPUs)"
        ),
        backend: str = typer.Option("local", "--backend", help="local (process pool) or ray"),
        retry_failed: bool = typer.Option(False, "--retry-failed", help="re-run runs recorded as failed"),
        quiet: bool = typer.Option(False, "--quiet", help="no progress output (failed runs are still named)"),
    ) -> None:
        """Run every fault once (and a baseline without), then write OUT/matrix.md and matrix.csv: fault,
        reaction, time to stop or to degrade, completed, what the map lost, verdict."""
        from rich.console import Console
        from rich.table import Table

        from sim.commands.sweep import run_with_progress
        from sim.runs.faults import MATRIX, write_matrix

        outcome = run_with_progress(file or MATRIX, out, workers, backend, None, retry_failed, 10_000, quiet)
        rows = write_matrix(out)
        table = Table(title=f"spr faults matrix → {out / 'matrix.md'}")
        for name in ("fault", "reaction", "after (s)", "standstill (s)", "completed", "verdict"):
            table.add_column(name)

        def cell(v, nd=3):
            return "–" if v is None else f"{v:.{nd}f}" if isinstance(v, float) else str(v)

        for r in rows:
            table.add_row(
                r["fault"],
                cell(r["reaction"]),
                cell(r["reaction_s"]),
                cell(r["stop_s"], 2),
                cell(r["completed"]),
                r["verdict"],
            )
        Console().print(table)
        failed = [r for r in rows if r["verdict"].startswith("FAIL")]
        typer.echo(
            f"{len(rows)} runs ({len(outcome.executed)} this time): {len(rows) - len(failed)} pass, "
            f"{len(failed)} fail; {out / 'matrix.md'}, {out / 'matrix.csv'}"
        )
        if failed:
            raise typer.Exit(1)
