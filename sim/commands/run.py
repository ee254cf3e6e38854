"""``spr run``: patrol a lot closed loop and write map, metrics and report; ``--print-config`` shows the
resolved scenario instead."""

from __future__ import annotations

from pathlib import Path

import typer

from sim.streams import machine_readable


def register(cli) -> None:
    @cli.app.command("run")
    @machine_readable("print_config")
    def run(
        scenario: str | None = typer.Argument(
            None, help="scenario TOML (or a name in scenarios/); default: built in"
        ),
        out: Path = typer.Option(
            Path("out/run"), "--out", help="output folder (replaced when the run finishes)"
        ),
        seed: int | None = typer.Option(None, "--seed", help="override the scenario seed"),
        layout: str | None = typer.Option(
            None, "--layout", help="perpendicular|angled|parallel|cluster2x2|mixed|random"
        ),
        appearance: str | None = typer.Option(None, "--appearance", help="default|hard|varied"),
        segmenter: str | None = typer.Option(None, "--segmenter", help="cnn|classical"),
        occupancy_source: str | None = typer.Option(
            None,
            "--occupancy-source",
            help="camera|rgbd|lrf|fused (lrf: markings, spots, occupancy from the LRF alone)",
        ),
        pipelined: bool = typer.Option(
            False,
            "--pipelined",
            help="perception in a worker thread, its results mapped one perception period later "
            "(stack.perception.workers = 2; deterministic; uses a second core)",
        ),
        rerun: Path | None = typer.Option(None, "--rerun", help="also write a rerun recording (.rrd)"),
        quiet: bool = typer.Option(False, "--quiet", help="no progress output"),
        force: bool = typer.Option(
            False, "--force", help="replace --out even if it holds something else than an earlier output"
        ),
        snapshot_every: float = typer.Option(
            60.0,
            "--snapshot-every",
            min=0.0,
            help="seconds of sim time between the map and metrics so far in OUT.partial (0: none)",
        ),
        print_config: bool = typer.Option(
            False,
            "--print-config",
            help="print the resolved scenario as TOML (as config.resolved.toml) and exit without running",
        ),
    ) -> None:
        """Patrol the scenario's lot on the estimated pose; write map.geojson, groundtruth.geojson, map.png,
        metrics.json, config.resolved.toml, report.md (and the .rrd with --rerun)."""
        from rich.console import Console

        from robot.config import ConfigError, dump_toml
        from sim.progress import Progress
        from sim.runs.outputs import check_output_dir
        from sim.runs.patrol import run as run_patrol
        from sim.scenario import load_scenario, resolve_path, scenario_overrides, with_occupancy_source
        from sim.streams import emit

        path = resolve_path(scenario) if scenario else None
        if path is not None and not path.is_file():
            raise ConfigError(f"{path}: no such scenario file")
        sc = load_scenario(path, scenario_overrides(seed, layout, appearance, segmenter, pipelined))
        if occupancy_source is not None:
            sc = with_occupancy_source(sc, occupancy_source)
        if print_config:
            emit(dump_toml(sc))
            return
        check_output_dir(out, "run", force)
        if rerun is not None and rerun.exists() and rerun.is_dir():
            raise typer.BadParameter(f"{rerun} is a folder", param_hint="--rerun")
        console = Console(stderr=True)
        with Progress("spr run: patrol", quiet=quiet) as bar:
            result = run_patrol(
                sc,
                out,
                rerun,
                progress=lambda f, t: bar.update(f, sim_time=t),
                force=force,
                snapshot_every=snapshot_every,
            )
        summary(result, out, console)


def summary(result, out, console) -> None:
    from rich.table import Table
    from rich.text import Text

    from sim.eval.report import fmt as f
    from sim.eval.report import mm

    m = result.metrics
    t = Table(title=Text(f"spr run → {out}"), show_header=True)  # Text: "[m]" is a unit, not markup
    t.add_column("metric")
    t.add_column("value", justify="right")

    sp, oc, mk = m["spots"]["overall"], m["occupancy"]["overall"], m["markings"]
    loc = m.get("localisation", {}).get("stack", {})
    rows = [
        ("spots precision / recall / F1", f"{f(sp['precision'])} / {f(sp['recall'])} / {f(sp['f1'])}"),
        ("spots TP / FN / FP", f"{sp['tp']} / {sp['fn']} / {sp['fp']}"),
        ("occupancy accuracy", f(oc["accuracy"])),
        ("markings recall / precision", f"{f(mk['recall'])} / {f(mk['precision'])}"),
        ("endpoint error median [m]", f(mk["endpoint_error_median_m"])),
        ("ATE RMSE [mm]", mm(loc.get("ate_rmse_m"))),
        (
            "dead-reckoning ATE RMSE [mm]",
            mm(m.get("localisation", {}).get("dead_reckoning", {}).get("ate_rmse_m")),
        ),
        ("cross-track RMSE [mm]", mm(m.get("control", {}).get("cross_track_rmse_m"))),
        ("sim / wall time [s]", f"{result.sim_time:.1f} / {result.wall_time:.1f}"),
        ("real-time factor", f(result.real_time_factor, 2)),
        ("patrol completed", str(m["run"]["patrol_completed"])),
    ]
    for k, v in rows:
        t.add_row(Text(k), Text(v))
    console.print(t)
    console.print(Text(f"wrote {', '.join(result.files)}"))
