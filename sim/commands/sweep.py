"""``spr sweep FILE --out DIR``: run a scenario sweep headless (local process pool or Ray), resumable;
``spr sweep report DIR``: tables and plots of the results; ``spr bench sweep``: backend scaling figures."""

from __future__ import annotations

from pathlib import Path

import typer

from sim.streams import emit_json, machine_readable


def run_with_progress(
    file: Path,
    out: Path,
    workers: int | None,
    backend: str,
    address: str | None,
    retry_failed: bool,
    max_runs: int,
    quiet: bool = False,
):
    """Load and run the sweep ``file`` into ``out`` with progress on stderr (:mod:`sim.progress`); an
    interrupt is one line and exit status 130 (the rows written are kept). Returns the
    :class:`SweepOutcome`."""
    from sim.cli import fail
    from sim.progress import Progress
    from sim.sweep.runner import run_sweep
    from sim.sweep.spec import load_sweep

    if backend not in ("local", "ray"):
        fail(f"--backend: expected local or ray, got {backend!r}")
    import os
    import sys

    if (
        os.getcwd() not in sys.path
    ):  # jobs given as package.module:function import from here, as with python -m
        sys.path.insert(0, os.getcwd())
    sweep = load_sweep(file, max_runs)
    failed = [0]
    with Progress(f"spr sweep {sweep.file.name}:", sweep.count, unit="runs", quiet=quiet) as bar:

        def tick(done: int, total: int, row: dict | None) -> None:
            if row is None:
                bar.restart(done, total)  # ETA from this call's runs only
                return
            if row["status"] != "ok":
                failed[0] += 1
                bar.print(f"run {row['index']} ({row['key']}) failed: {row['error']}")
            bar.update(done, note=f"{failed[0]} failed" if failed[0] else "")

        outcome = run_sweep(
            sweep,
            out,
            backend=backend,
            workers=workers,
            address=address,
            retry_failed=retry_failed,
            progress=tick,
        )
    if outcome.interrupted:
        typer.echo(
            f"spr: interrupted: {outcome.skipped + len(outcome.executed)} of {outcome.total} runs recorded "
            f"in {out / 'results.csv'}; run the same command again to resume",
            err=True,
        )
        raise typer.Exit(130)
    return outcome


def register(cli) -> None:
    @cli.app.command("sweep")
    def sweep_cmd(
        file: str = typer.Argument(..., help="sweep file (TOML, see scenarios/sweeps/), or `report`"),
        report_dir: Path | None = typer.Argument(
            None, metavar="[DIR]", help="with `report`: a results folder"
        ),
        out: Path | None = typer.Option(None, "--out", help="results folder (re-run the command to resume)"),
        workers: int | None = typer.Option(
            None, "--workers", min=1, max=4096, help="parallel runs (default: CPUs)"
        ),
        backend: str = typer.Option(
            "local", "--backend", help="local (process pool) or ray (extra 'cluster')"
        ),
        address: str | None = typer.Option(
            None, "--address", help="Ray cluster address (default: start a local Ray)"
        ),
        retry_failed: bool = typer.Option(False, "--retry-failed", help="re-run runs recorded as failed"),
        quiet: bool = typer.Option(False, "--quiet", help="no progress output (failed runs are still named)"),
        max_runs: int = typer.Option(
            10_000, "--max-runs", min=1, help="refuse a sweep of more runs than this (before any run)"
        ),
    ) -> None:
        """Run every run of a sweep FILE not yet in DIR/results.csv (one row per run; Ctrl-C keeps them).
        `spr sweep report DIR` writes grouped tables and metric-vs-parameter plots into DIR/report.md."""
        from sim.cli import fail

        if file == "report" and not Path(file).is_file():
            if report_dir is None:
                fail("spr sweep report: give the results folder DIR")
            from sim.sweep.report import write_report

            typer.echo(f"wrote {write_report(report_dir)}")
            return
        if report_dir is not None:
            fail(f"spr sweep: unexpected argument {str(report_dir)!r}")
        if out is None:
            fail("spr sweep: --out DIR is required")
        outcome = run_with_progress(Path(file), out, workers, backend, address, retry_failed, max_runs, quiet)
        typer.echo(
            f"{outcome.total} runs: {outcome.skipped} already done, {outcome.ok} ok, "
            f"{len(outcome.failed)} failed this time ({outcome.wall_s:.1f} s); "
            f"results in {out / 'results.csv'}"
        )
        if outcome.failed:
            typer.echo(f"failed runs, their errors and tracebacks: {out / 'failures.json'}")
            raise typer.Exit(1)

    @cli.bench.command("sweep")
    @machine_readable("json_out")
    def bench_cmd(
        runs: int = typer.Option(6, min=2, max=1000, help="runs per measurement"),
        job: str = typer.Option("drive", help="job of the benchmark sweep (drive, tune or run)"),
        seconds: float = typer.Option(30.0, min=0.1, help="drive job: simulated seconds per run"),
        rounds: int = typer.Option(3, min=1, max=100, help="alternating measurement rounds (medians)"),
        ray: bool = typer.Option(True, "--ray/--no-ray", help="also measure the Ray backend"),
        json_out: bool = typer.Option(False, "--json", help="print one JSON object"),
    ) -> None:
        """Scaling efficiency speedup(n)/n at 1 and 2 workers, Ray vs local throughput, per-run overhead."""

        from rich.console import Console
        from rich.table import Table

        from sim.bench.sweep import bench_sweep

        res = bench_sweep(runs=runs, job=job, seconds=seconds, with_ray=ray, rounds=rounds)
        if json_out:
            emit_json(res)
            return
        table = Table(
            title=f"spr bench sweep ({res['runs']} {res['job']} runs per measurement, {res['rounds']} rounds)"
        )
        table.add_column("figure")
        table.add_column("value", justify="right")
        table.add_column("target", justify="right")
        from rich.markup import escape

        for name, value, target in res["table"]:
            table.add_row(escape(name), value, target)
        Console().print(table)
